"""Recorder benchmarks (printed as one JSON object).

The recorder runs as its own process (``python -m services.recorder``) behind a Zenoh
router on 127.0.0.1 (another process); this script publishes and afterwards counts what
is on disk.

1. ``small``: hand-observation messages (~200 bytes, each with its own ``seq``), published
   paced at ``BENCH_REC_RATE`` (default 25,000/s) for ``BENCH_REC_SECONDS`` (default 4 s)
   by a bare Zenoh publisher (so the publisher is not the bottleneck).  Target: >= 20,000
   messages/s recorded, i.e. on disk; the recorded rate is taken from the file (count over
   the span of receive times).  ``small_unpaced`` publishes as fast as possible to show the
   ceiling (drops there are reported, not a target).
2. ``rgbd``: two cameras (``camera/hand/rgbd``, ``camera/scene/rgbd``), 320x240 JPEG colour
   + 16-bit PNG depth, 30 Hz each for ``BENCH_REC_RGBD_SECONDS`` (default 10 s), through the
   service runtime's publishers.  Target: no drops (messages published = messages on disk).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pickassist.bus.codec import encode  # noqa: E402
from pickassist.bus.examples import example  # noqa: E402
from pickassist.bus.images import encode_jpeg, encode_png16  # noqa: E402
from pickassist.bus.keys import key_for, status_key  # noqa: E402
from pickassist.bus.runtime import Service  # noqa: E402
from pickassist.bus.session import client_config, free_port, open_session  # noqa: E402
from pickassist.bus.testing import RouterProcess  # noqa: E402
from pickassist.recording import summary  # noqa: E402

RATE = float(os.environ.get("BENCH_REC_RATE", "25000"))
SECONDS = float(os.environ.get("BENCH_REC_SECONDS", "4"))
RGBD_SECONDS = float(os.environ.get("BENCH_REC_RGBD_SECONDS", "10"))
HAND_KEY = key_for("hand_observation", side="right")


class RecorderProcess:
    def __init__(self, port: int, path: Path):
        env = dict(os.environ, PYTHONPATH=str(REPO), PICKASSIST_LOG_LEVEL="WARNING")
        self.proc = subprocess.Popen([sys.executable, "-m", "services.recorder", "--connect",
                                      f"tcp/127.0.0.1:{port}", "-o", str(path)], cwd=REPO, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.proc.stdout.readline()
        self.path = path

    def status(self, session) -> dict | None:
        replies = list(session.get(status_key("recorder"), timeout=1))
        return json.loads(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else None

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)


def _wait_recording(rec: RecorderProcess, session, probe) -> None:
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        probe()
        st = rec.status(session)
        if st and st["in"] > 0:
            return
        time.sleep(0.1)
    raise RuntimeError("recorder did not start recording")


def _wait_quiet(rec: RecorderProcess, session, keys: list[str], expect: int) -> dict:
    """Wait until the recorder has received ``expect`` messages on ``keys`` or stops receiving."""
    last, still, st = -1, 0, {}
    while still < 10:
        st = rec.status(session) or st
        got = sum(st.get("per_key", {}).get(k, {}).get("received", 0) for k in keys)
        if got >= expect:
            return st
        still = still + 1 if got == last else 0
        last = got
        time.sleep(0.2)
    return st


def bench_small(port: int, tmp: Path, rate: float | None = RATE) -> dict:
    """``rate=None``: publish as fast as possible (the recorder's ceiling, drops allowed)."""
    path = tmp / f"small-{rate or 'max'}.mcap"
    rec = RecorderProcess(port, path)
    s = None
    try:
        s = open_session(client_config(port), wait_s=10)
        pub = s.declare_publisher(HAND_KEY)
        _wait_recording(rec, s, lambda: s.put("probe/start", b"\x80"))
        n = int((rate or RATE) * SECONDS)
        base = example("hand_observation")
        payloads = [encode("hand_observation", dict(base, seq=i, stamp_ns=base["stamp_ns"] + i)) for i in range(n)]
        batch = max(1, int((rate or RATE) / 1000))  # send in 1 ms slots
        t0 = time.monotonic()
        for i in range(0, n, batch):
            for p in payloads[i:i + batch]:
                pub.put(p)
            if rate is not None:
                d = t0 + (i + batch) / rate - time.monotonic()
                if d > 0:
                    time.sleep(d)
        pub_s = time.monotonic() - t0
        st = _wait_quiet(rec, s, [HAND_KEY], n)
        t_rec = time.monotonic() - t0
    finally:
        rec.stop()
        if s is not None:
            s.close()
    info = summary(path)
    ch = [c for c in info["channels"] if c["key"] == HAND_KEY]
    on_disk = ch[0]["count"] if ch else 0
    # Recorded rate from the file: messages over the span of their receive (log) times.
    return {"paced_rate_hz": rate, "published": n, "publish_rate_hz": round(n / pub_s, 1), "on_disk": on_disk,
            "dropped": n - on_disk, "recorded_rate_hz": ch[0]["rate_hz"] if ch else 0.0, "wall_s": round(t_rec, 2),
            "recorder_dropped_queue": st.get("dropped"), "file_complete": info["complete"],
            "file_bytes": info["size_bytes"], "target_rate_hz": 20000}


def _frames(k: int, w: int = 320, h: int = 240, seed: int = 0) -> list[tuple[bytes, bytes]]:
    """k distinct synthetic RGB-D frames: a moving gradient scene with noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for i in range(k):
        rgb = np.stack([(xx + 4 * i) % 256, (yy + 2 * i) % 256, (xx + yy) % 256], -1).astype(np.uint8)
        rgb = np.clip(rgb + rng.integers(-8, 8, rgb.shape), 0, 255).astype(np.uint8)
        depth = (800 + 300 * np.sin((xx + 5 * i) / 40.0) + rng.integers(-5, 5, (h, w))).astype(np.uint16)
        out.append((encode_jpeg(rgb), encode_png16(depth)))
    return out


def bench_rgbd(port: int, tmp: Path) -> dict:
    path = tmp / "rgbd.mcap"
    rec = RecorderProcess(port, path)
    svc = Service("bench_world", client_config(port))
    pubs = {name: svc.publisher("camera_frame", name=name) for name in ("hand", "scene")}
    frames = _frames(30)
    sent = {pub.key: 0 for pub in pubs.values()}
    sizes = []
    s = None
    try:
        svc.start()
        s = open_session(client_config(port), wait_s=10)
        _wait_recording(rec, s, lambda: s.put("probe/start", b"\x80"))
        base = example("camera_frame", width=320, height=240)
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < RGBD_SECONDS:
            color, depth = frames[i % len(frames)]
            for name, pub in pubs.items():
                msg = dict(base, camera=name, seq=i, stamp_ns=time.time_ns(),
                           color=dict(base["color"], data=color), depth=dict(base["depth"], data=depth))
                if pub.publish(msg):
                    sent[pub.key] += 1
                if i == 0:
                    sizes.append(len(encode("camera_frame", msg)))
            i += 1
            d = t0 + i / 30.0 - time.monotonic()
            if d > 0:
                time.sleep(d)
        total = sum(sent.values())
        _wait_quiet(rec, s, list(sent), total)
    finally:
        rec.stop()
        svc.stop()
        if s is not None:
            s.close()
    info = summary(path)
    disk = {c["key"]: c["count"] for c in info["channels"]}
    per = {k: {"published": v, "on_disk": disk.get(k, 0)} for k, v in sent.items()}
    return {"streams": per, "frame_bytes": sizes, "seconds": RGBD_SECONDS,
            "no_drops": all(v["published"] == v["on_disk"] for v in per.values()),
            "file_bytes": info["size_bytes"], "file_complete": info["complete"]}


def main() -> int:
    result = {"benchmark": "bench_recorder", "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0]}
    port = free_port()
    router = RouterProcess(port).start()
    try:
        with tempfile.TemporaryDirectory() as d:
            result["small"] = bench_small(port, Path(d))
            result["small_unpaced"] = bench_small(port, Path(d), rate=None)
            result["rgbd"] = bench_rgbd(port, Path(d))
    finally:
        router.stop()
    result["small_met"] = result["small"]["dropped"] == 0 and result["small"]["recorded_rate_hz"] >= 20000
    result["rgbd_met"] = result["rgbd"]["no_drops"]
    result["load_avg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
