"""Bus benchmarks (printed as one JSON object).

1. Codec: encode + validate + decode of a hand-observation message (target <= 20 us).
   ``codec_us`` = pack (no validation) + unpack + validate, i.e. one validation as a
   receiver does it; ``codec_validate_both_us`` validates on encode too (what
   ``Publisher.publish`` + a subscriber do together).
2. Latency, publisher to subscriber through a Zenoh router on 127.0.0.1 (its own process),
   for a hand-observation message (target p50 <= 0.5 ms, p99 <= 2 ms).  The subscriber runs
   in a second process; both read CLOCK_MONOTONIC, which is system-wide on Linux.
   ``runtime``: ``Publisher.publish`` (validate + encode + put) -> router ->
   subscriber :class:`Service` (ring, service thread, decode + validate, callback).
   ``zenoh``: bare ``put`` -> router -> bare subscriber callback + decode, for reference.
   Messages are paced at 500 Hz; the first 200 are warm-up.  The runtime figure is the
   median over 3 runs (each run listed), because the machine is shared.
   ``*_access_control``: the same through a second router that runs the cell's access
   control (:mod:`pickassist.bus.access`; publisher and subscriber authenticated as the
   tracker and the predictor, whose keys these are), its runs alternated with the plain
   router's in the same process: what checking every message against the rules costs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import timeit
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pickassist.bus.codec import decode, encode  # noqa: E402
from pickassist.bus.examples import example  # noqa: E402
from pickassist.bus.keys import MESSAGE_TYPES, key_for  # noqa: E402
from pickassist.bus.session import client_config, free_port, open_session  # noqa: E402
from pickassist.bus.testing import RouterProcess  # noqa: E402

N_LAT = int(os.environ.get("BENCH_BUS_N", "3000"))
PERIOD_S = 0.002
RUNS = int(os.environ.get("BENCH_BUS_RUNS", "3"))

SUB_SCRIPT = r"""
import json, sys, time, threading
from pickassist.bus.runtime import Service
from pickassist.bus.codec import decode
from pickassist.bus.keys import key_for
from pickassist.bus.session import client_config, open_session
port, mode, n = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
lat = []
done = threading.Event()
def record(msg):
    # stamp_ns carries the publisher's CLOCK_MONOTONIC at publish time
    lat.append(time.monotonic_ns() - msg["stamp_ns"])
    if len(lat) >= n:
        done.set()
if mode == "runtime":
    svc = Service("bench_sub", client_config(port))
    svc.subscribe("hand_observation", lambda m, k: record(m) if m["seq"] >= 0 else None, latest=False)
    svc.start()
else:
    s = open_session(client_config(port), wait_s=10)
    sub = s.declare_subscriber(key_for("hand_observation", side="right"), lambda smp: record(decode("hand_observation", smp.payload.to_bytes())))
print("ready", flush=True)
done.wait(120)
print(json.dumps(lat), flush=True)
if mode == "runtime":
    svc.stop()
else:
    s.close()
"""


def percentile(xs, q):
    xs = sorted(xs)
    if not xs:
        return None
    k = (len(xs) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def bench_codec() -> dict:
    """Best of 5 runs of 20,000; CPU time of this process (``process_time``) and wall time."""
    msg = example("hand_observation")
    payload = encode("hand_observation", msg)
    n = 20000
    one = lambda: decode("hand_observation", encode("hand_observation", msg, validate=False))  # noqa: E731
    both = lambda: decode("hand_observation", encode("hand_observation", msg))  # noqa: E731
    cpu = [timeit.Timer(one, timer=time.process_time).timeit(n) / n * 1e6 for _ in range(5)]
    wall = [timeit.Timer(one).timeit(n) / n * 1e6 for _ in range(5)]
    cpu_both = [timeit.Timer(both, timer=time.process_time).timeit(n) / n * 1e6 for _ in range(5)]
    by_type = {}
    for t in sorted(MESSAGE_TYPES):
        m = example(t, images=True, width=320, height=240) if t == "camera_frame" else example(t)
        f = lambda m=m, t=t: decode(t, encode(t, m, validate=False))  # noqa: E731
        by_type[t] = round(min(timeit.Timer(f, timer=time.process_time).timeit(2000) / 2000 * 1e6 for _ in range(3)), 2)
    return {"payload_bytes": len(payload), "codec_us": round(min(cpu), 2), "codec_us_by_type": by_type, "codec_us_median": round(sorted(cpu)[2], 2),
            "codec_wall_us": round(min(wall), 2), "codec_validate_both_us": round(min(cpu_both), 2),
            "target_codec_us": 20, "codec_met": min(cpu) <= 20, "load_avg_1min": os.getloadavg()[0]}


def bench_latency(port: int, mode: str, creds: Path | None = None) -> dict:
    from pickassist.bus.access import CREDENTIALS_ENV

    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop(CREDENTIALS_ENV, None)
    os.environ.pop(CREDENTIALS_ENV, None)
    if creds is not None:  # the subscriber as the predictor, the publisher (here) as the tracker
        env[CREDENTIALS_ENV] = str(creds / "predictor.credentials")
        os.environ[CREDENTIALS_ENV] = str(creds / "tracker.credentials")
    warm = 200
    svc = s = None
    proc = subprocess.Popen([sys.executable, "-c", SUB_SCRIPT, str(port), mode, str(N_LAT + warm)],
                            stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        assert proc.stdout.readline().strip() == "ready"
        if mode == "runtime":
            from pickassist.bus.runtime import Service
            svc = Service("bench_pub", client_config(port))
            pub = svc.publisher("hand_observation", side="right")
            svc.start()
            put = pub.publish
        else:
            s = open_session(client_config(port), wait_s=10)
            zpub = s.declare_publisher(key_for("hand_observation", side="right"), express=True)
            put = lambda m: zpub.put(encode("hand_observation", m))  # noqa: E731
        time.sleep(1.0)  # let the subscription reach the publisher's session
        msg = example("hand_observation")
        seq = 0
        t_next = time.monotonic()
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            msg = dict(msg, seq=seq, stamp_ns=time.monotonic_ns())
            put(msg)
            seq += 1
            t_next += PERIOD_S
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if seq > (N_LAT + warm) * 3:
                break
        out, _ = proc.communicate(timeout=30)
        lat = json.loads(out.strip().splitlines()[-1])[warm:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        if svc is not None:
            svc.stop()
        if s is not None:
            s.close()
    ms = [x / 1e6 for x in lat]
    return {"n": len(ms), "published": seq, "p50_ms": round(percentile(ms, 0.5), 4),
            "p90_ms": round(percentile(ms, 0.9), 4), "p99_ms": round(percentile(ms, 0.99), 4),
            "max_ms": round(max(ms), 4)}


def main() -> int:
    result = {"benchmark": "bench_bus", "cpus": os.cpu_count()}
    result.update(bench_codec())
    import tempfile

    port, secured_port = free_port(), free_port()
    creds = Path(tempfile.mkdtemp(prefix="bench-bus-access-")) / "creds"
    router = RouterProcess(port).start()
    secured = RouterProcess(secured_port, access_dir=creds).start()
    try:
        runs, acl_runs = [], []
        for _ in range(RUNS):  # alternated: the machine's load drifts
            runs.append(bench_latency(port, "runtime"))
            acl_runs.append(bench_latency(secured_port, "runtime", creds))
        result["latency_zenoh"] = bench_latency(port, "zenoh")
        result["latency_zenoh_access_control"] = bench_latency(secured_port, "zenoh", creds)
    finally:
        router.stop()
        secured.stop()
        import shutil
        shutil.rmtree(creds.parent, ignore_errors=True)
    # The machine is shared: report every run and their medians.
    result["latency_runtime_runs"] = runs
    rt = {k: round(sorted(r[k] for r in runs)[len(runs) // 2], 4) for k in ("p50_ms", "p90_ms", "p99_ms", "max_ms")}
    result["latency_runtime"] = rt
    result["latency_runtime_access_control_runs"] = acl_runs
    result["latency_runtime_access_control"] = {
        k: round(sorted(r[k] for r in acl_runs)[len(acl_runs) // 2], 4) for k in ("p50_ms", "p90_ms", "p99_ms", "max_ms")}
    result["target_p50_ms"], result["target_p99_ms"] = 0.5, 2.0
    result["latency_met"] = rt["p50_ms"] <= 0.5 and rt["p99_ms"] <= 2.0
    result["load_avg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
