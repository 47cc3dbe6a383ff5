# One command per job. Each target installs what it needs first, so a fresh
# machine (Debian, Python 3.11, root) needs nothing done by hand.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= out

.PHONY: setup run eval test bench scenarios clean

$(STAMP): pyproject.toml scripts/system-deps.sh
	bash scripts/system-deps.sh
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# Main job: the cell on the embedded router, each task once with a held-out person;
# prints the reports (out/scenarios/summary.md, one folder per run with its recording).
run: $(STAMP)
	@# the summary is shown whatever the runs gave; the exit status says whether all succeeded
	@rm -f $(OUT)/scenarios/summary.md
	$(BIN)/pickassist scenario all --out $(OUT)/scenarios; rc=$$?; \
		[ ! -f $(OUT)/scenarios/summary.md ] || cat $(OUT)/scenarios/summary.md; exit $$rc

# The paper's evaluation on the synthetic covering set (Figs. 8-16, Table 2).
eval: $(STAMP)
	$(BIN)/pickassist demos synth ocwc $(OUT)/ocwc --seed 0 --force
	$(BIN)/pickassist demos synth ocwc-unseen $(OUT)/ocwc-unseen --seed 0 --force
	$(BIN)/pickassist eval $(OUT)/ocwc -o $(OUT)/eval-ocwc --all --unseen $(OUT)/ocwc-unseen --force
	@echo "report: $(OUT)/eval-ocwc/report.md"
	@cat $(OUT)/eval-ocwc/report.md

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The cell, 10 seeded runs per task (the issue's success series; ~25 min on 2 cores).
scenarios: $(STAMP)
	@# the summary is shown whatever the runs gave; the exit status says whether all succeeded
	@rm -f $(OUT)/scenarios-10/summary.md
	$(BIN)/pickassist scenario all --runs 10 --out $(OUT)/scenarios-10; rc=$$?; \
		[ ! -f $(OUT)/scenarios-10/summary.md ] || cat $(OUT)/scenarios-10/summary.md; exit $$rc

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) $(OUT)
