"""The first messages over ~3 KB a session sends, with Zenoh's shared memory off and on.

Zenoh (1.x) has a shared-memory transport, on by default, that carries every message
over ~3 KB between processes of one host through a shared segment set up on first use.
``config/*.json5`` turn it off.  This benchmark shows why, with the two settings as
peers in the same run (alternated, ``--repeats`` times each):

A router (its own process), ``--subscribers`` subscriber processes and a publisher (this
process), all on 127.0.0.1.  The publisher sends ``--rounds`` rounds 0.1 s apart, each a
plan-sized message (4700 B, a covering's first plan), an intent-sized one (180 B) and a
prediction-sized one (6700 B): the predictor's outputs for one hand sample.  For every
message: how long ``put`` took, and when each subscriber got it after ``put`` returned
(``time.monotonic_ns``, one clock for all processes on Linux).

Measured (2 cores, lightly loaded, 3 subscribers, 5 runs each): the worst put plus
arrival of the first two rounds was 8.0-16.2 ms with shared memory on (round 0 arrived
5.7-12.1 ms after its put; one run's round-1 put took 6.6 ms) and 1.1-1.6 ms with it off.
From round 2 on both are alike (at most 1.2 and 1.0 ms).

    python benchmarks/bench_shared_memory.py [--rounds 8] [--subscribers 3] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import zenoh  # noqa: E402

from pickassist.bus.keys import key_for  # noqa: E402
from pickassist.bus.session import client_config, free_port, open_session, router_config  # noqa: E402

KEYS_SIZES = ((key_for("robot_plan"), 4700), (key_for("task_intent"), 180), (key_for("human_prediction"), 6700))

ROUTER_SCRIPT = r"""
import json, signal, sys
import zenoh
from pickassist.bus.session import to_zenoh
cfg = json.loads(sys.argv[1])
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
s = zenoh.open(to_zenoh(cfg))
print("ready", flush=True)
signal.sigwait({signal.SIGTERM})
s.close()
"""

SUB_SCRIPT = r"""
import json, sys, time
from pickassist.bus.session import open_session
cfg, keys = json.loads(sys.argv[1]), json.loads(sys.argv[2])
s = open_session(cfg, wait_s=10)
got = []
subs = [s.declare_subscriber(k, lambda smp: got.append((time.monotonic_ns(), str(smp.key_expr))))
        for k in keys]
print("ready", flush=True)
sys.stdin.readline()
for x in subs:
    x.undeclare()
s.close()
print(json.dumps(got), flush=True)
"""


def with_shared_memory(cfg: dict, enabled: bool) -> dict:
    out = json.loads(json.dumps(cfg))
    out.setdefault("transport", {})["shared_memory"] = {"enabled": enabled}
    return out


def one_run(shm: bool, rounds: int, n_subs: int) -> dict:
    """Rounds of the predictor's three outputs through a router; per message put and delivery times."""
    port = free_port()
    procs = []
    env = {"PYTHONPATH": str(REPO)}
    try:
        router = subprocess.Popen([sys.executable, "-c", ROUTER_SCRIPT,
                                   json.dumps(with_shared_memory(router_config(port), shm))],
                                  stdout=subprocess.PIPE, text=True, cwd=REPO, env=env)
        procs.append(router)
        assert router.stdout.readline().strip() == "ready"
        subs = []
        for _ in range(n_subs):
            p = subprocess.Popen([sys.executable, "-c", SUB_SCRIPT,
                                  json.dumps(with_shared_memory(client_config(port), shm)),
                                  json.dumps([k for k, _ in KEYS_SIZES])],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=REPO, env=env)
            procs.append(p)
            assert p.stdout.readline().strip() == "ready"
            subs.append(p)
        session = open_session(with_shared_memory(client_config(port), shm), wait_s=10)
        try:
            pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.DROP, express=True)
                    for k, _ in KEYS_SIZES}
            time.sleep(1.0)  # declarations settle
            puts = []
            for r in range(rounds):
                for k, n in KEYS_SIZES:
                    payload = b"x" * n
                    t0 = time.monotonic_ns()
                    pubs[k].put(payload)
                    puts.append((r, k, t0, time.monotonic_ns()))
                time.sleep(0.1)
            time.sleep(0.3)
        finally:
            session.close()
        received = []
        for p in subs:
            p.stdin.write("\n")
            p.stdin.flush()
            received.append(json.loads(p.stdout.readline()))
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
            p.wait(10)
    per_round = []
    for r in range(rounds):
        put_ms, arrive_ms = [], []
        for i, (rr, k, t0, t1) in enumerate(puts):
            if rr != r:
                continue
            put_ms.append((t1 - t0) * 1e-6)
            nth = sum(1 for x in puts[:i] if x[1] == k)
            for got in received:
                times = [t for t, key in got if key == k]
                arrive_ms.append((times[nth] - t1) * 1e-6 if nth < len(times) else None)
        lost = sum(a is None for a in arrive_ms)
        arr = [a for a in arrive_ms if a is not None]
        per_round.append({"round": r, "put_max_ms": max(put_ms), "arrival_max_ms": max(arr) if arr else None,
                          "lost": lost})
    return {"shared_memory": shm, "rounds": per_round}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--subscribers", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    runs = []
    for _ in range(args.repeats):
        for shm in (False, True):  # alternated: both see the same machine load
            runs.append(one_run(shm, args.rounds, args.subscribers))

    def summary(shm: bool) -> dict:
        mine = [r["rounds"] for r in runs if r["shared_memory"] is shm]
        first = [rs[0]["arrival_max_ms"] for rs in mine]
        second_put = [rs[1]["put_max_ms"] for rs in mine]
        later = [x["arrival_max_ms"] for rs in mine for x in rs[2:] if x["arrival_max_ms"] is not None]
        # what a plan of those rounds can lose: a blocked put plus a late arrival
        worst = [max(x["put_max_ms"] + (x["arrival_max_ms"] or 0.0) for x in rs[:2]) for rs in mine]
        return {"first_two_rounds_worst_ms": worst, "round0_arrival_max_ms": first, "round1_put_max_ms": second_put,
                "later_rounds_arrival_max_ms": max(later) if later else None,
                "lost": sum(x["lost"] for rs in mine for x in rs)}

    print(json.dumps({"benchmark": "shared_memory_first_messages", "subscribers": args.subscribers,
                      "sizes_bytes": [n for _, n in KEYS_SIZES], "shared_memory_off": summary(False),
                      "shared_memory_on": summary(True), "runs": runs}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
