"""Helpers for tests and benchmarks that need a real Zenoh router on 127.0.0.1.

:class:`RouterProcess` runs ``python -m pickassist.bus.router`` on a given port and stops
it by its PID; :func:`wait_until` polls a condition with a deadline so a test that would
hang fails instead.  ``tests/conftest.py`` wraps these as the ``zenoh_router`` fixture.
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


class RouterProcess:
    """A Zenoh router process on ``tcp/127.0.0.1:<port>`` that this test run owns."""

    def __init__(self, port: int, connect: tuple[str, ...] = (), access_dir: str | os.PathLike | None = None):
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.connect = tuple(connect)  # other routers it links to (``--connect``)
        self.access_dir = access_dir  # its credentials directory (``--access-control``), if any
        self.proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def client_config(self) -> dict:
        from pickassist.bus.session import client_config
        return client_config(self.port)

    def start(self, timeout_s: float = 15.0) -> "RouterProcess":
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        links = [a for ep in self.connect for a in ("--connect", ep)]
        if self.access_dir is not None:
            links += ["--access-control", str(self.access_dir)]
        self.proc = subprocess.Popen([sys.executable, "-m", "pickassist.bus.router", "--port", str(self.port),
                                      *links], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, cwd=REPO)
        deadline = time.monotonic() + timeout_s
        line = b""
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if r:
                line = self.proc.stdout.readline()
                break
            if self.proc.poll() is not None:
                break
        if not line.startswith(b"ready"):
            self.stop()
            raise RuntimeError(f"router on port {self.port} did not start")
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        proc, self.proc = self.proc, None
        if proc is None or proc.poll() is not None:
            return
        os.kill(proc.pid, 15)  # SIGTERM, by PID
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, 9)
            proc.wait(timeout_s)
        if proc.stdout:
            proc.stdout.close()

    def restart(self) -> "RouterProcess":
        self.stop()
        return self.start()


def wait_until(pred, timeout_s: float = 10.0, interval_s: float = 0.02) -> bool:
    """Poll ``pred()`` until true or ``timeout_s``; return its last truth value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(interval_s)
    return bool(pred())
