"""Which trials make up ``pickassist eval``: the paper's §5.1–5.2, one entry each.

=====================  ==========================================================
experiment             what it runs (all leave-one-out unless noted)
=====================  ==========================================================
``phase``              §5.1 / Fig. 8 and §5.2.2 / Fig. 12–14: IProMP (no
                       environment) with every phase estimator: SUII, MAP, DI,
                       MLE, and the two oracles (true index, true duration)
``env_loo``            §5.2.1 / Fig. 10: EIProMP + SUII, the right environment
                       given, on the chosen test demos
``env_trials``         §5.2.3 / Fig. 15: EIProMP (right env, wrong env) against
                       IProMP, on ``trials`` seeded random held-out demos
``unseen``             §5.2.4 / Table 2, Fig. 16: fitted on the whole set, tested
                       on demos recorded under environments it never saw
=====================  ==========================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from pickassist.demos.format import DemoSet
from pickassist.evaluation.experiments import DEFAULT_RATIOS, PAPER_TEST_DEMOS, Arm, Trial, run_trials
from pickassist.errors import UserError
from pickassist.forecast import ForecastConfig

__all__ = ["EvalPlan", "plan_for", "run_plan"]


@dataclass
class Step:
    experiment: str
    arms: list[Arm]
    test_indices: list[int] = field(default_factory=list)
    test_demos: object = None
    ratios: tuple = DEFAULT_RATIOS

    def n_trials(self) -> int:
        n = len(self.test_demos.demos) if self.test_demos is not None else len(self.test_indices)
        return n * len(self.ratios) * len(self.arms)


@dataclass
class EvalPlan:
    steps: list[Step]
    skipped: dict[str, str]
    test_indices: list[int]
    trial_indices: list[int]

    def n_trials(self) -> int:
        return sum(s.n_trials() for s in self.steps)


def _resolve_tests(demo_set: DemoSet, test_demos: Sequence[int] | None, all_demos: bool) -> list[int]:
    n = len(demo_set.demos)
    if all_demos:
        return list(range(n))
    if test_demos is None:
        test_demos = [k for k in PAPER_TEST_DEMOS if k <= n] if n >= max(PAPER_TEST_DEMOS) else \
            sorted({max(1, round(n * f)) for f in (0.1, 0.4, 0.7, 1.0)})
    bad = [k for k in test_demos if not 1 <= k <= n]
    if bad:
        raise UserError(f"--test-demos: {bad} out of range 1..{n} (the set has {n} demos)")
    return [k - 1 for k in test_demos]


def plan_for(demo_set: DemoSet, *, test_demos: Sequence[int] | None = None, all_demos: bool = False,
             trials: int = 10, seed: int = 0, ratios: Sequence[float] = DEFAULT_RATIOS,
             unseen: DemoSet | None = None, only: Sequence[str] | None = None) -> EvalPlan:
    """Choose the experiments a set supports (SUII needs a phase axis, EIProMP an environment)."""
    if len(demo_set.demos) < 3:
        raise UserError(f"evaluation needs at least 3 demos, the set has {len(demo_set.demos)}")
    tests = _resolve_tests(demo_set, test_demos, all_demos)
    ratios = tuple(float(r) for r in ratios)
    has_axis = demo_set.phase_axis is not None
    has_env = bool(demo_set.env_names)
    rng = np.random.default_rng(seed)
    trial_idx = sorted(rng.choice(len(demo_set.demos), size=min(trials, len(demo_set.demos)),
                                  replace=False).tolist())
    steps: list[Step] = []
    skipped: dict[str, str] = {}

    phase_arms = [Arm("time:ipromp", m) for m in ("map", "di", "mle", "oracle")]
    if has_axis:
        phase_arms = [Arm("index:ipromp", "suii"), Arm("index:ipromp", "oracle_index")] + phase_arms
    steps.append(Step("phase", phase_arms, tests, ratios=ratios))

    if has_env and has_axis:
        steps.append(Step("env_loo", [Arm("index:eipromp", "suii", "right")], tests, ratios=ratios))
        steps.append(Step("env_trials", [
            Arm("index:eipromp", "suii", "right"),
            Arm("index:eipromp", "suii", "wrong"),
            Arm("index:joint", "suii", "right"),
            Arm("index:ipromp", "suii", "none"),
        ], trial_idx, ratios=ratios))
        if unseen is not None:
            _check_compatible(demo_set, unseen)
            steps.append(Step("unseen", [Arm("index:eipromp", "suii", "right"),
                                         Arm("index:ipromp", "suii", "none")],
                              test_demos=unseen, ratios=ratios))
        else:
            skipped["unseen"] = "no set of unseen environments given (--unseen DIR)"
    else:
        why = "the set has no phase_axis" if not has_axis else "the set has no environment parameters"
        for name in ("env_loo", "env_trials", "unseen"):
            skipped[name] = why
    if only:
        unknown = set(only) - {s.experiment for s in steps} - set(skipped)
        if unknown:
            raise UserError(f"--only: unknown experiment(s) {sorted(unknown)}; "
                            "choose from phase, env_loo, env_trials, unseen")
        steps = [s for s in steps if s.experiment in only]
        if not steps:  # (it wrote an empty report and said why only inside report.json)
            raise UserError("--only: nothing to run: " + "; ".join(
                f"{name} skipped, {skipped[name]}" for name in only if name in skipped))
    return EvalPlan(steps, skipped, tests, trial_idx)


def _check_compatible(train: DemoSet, other: DemoSet) -> None:
    for attr in ("human_columns", "robot_columns", "env_names", "phase_axis"):
        if getattr(train, attr) != getattr(other, attr):
            raise UserError(f"--unseen set differs from the training set in {attr}: "
                            f"{getattr(other, attr)} vs {getattr(train, attr)}")


def run_plan(demo_set: DemoSet, plan: EvalPlan, config: ForecastConfig = ForecastConfig(),
             progress: Callable[[int], None] | None = None) -> list[Trial]:
    trials: list[Trial] = []
    for step in plan.steps:
        trials += run_trials(step.experiment, demo_set, step.test_indices, step.ratios, step.arms,
                             config=config,
                             test_demos=None if step.test_demos is None else step.test_demos.demos,
                             progress=progress)
    return trials
