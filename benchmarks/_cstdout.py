"""Shared set-up of the perception benchmarks (run as scripts from this folder)."""

from __future__ import annotations

import contextlib
import os
import sys


@contextlib.contextmanager
def json_only_stdout():
    """pybullet and open3d print to the C stdout: send it to stderr meanwhile, so the
    benchmark's stdout holds its JSON only."""
    real = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(real, 1)
        os.close(real)


def one_cpu() -> dict:
    """Run on one CPU with one OpenCV thread (the figures are per core); what was set."""
    import cv2

    cv2.setNumThreads(1)
    cpu = sorted(os.sched_getaffinity(0))[0]
    os.sched_setaffinity(0, {cpu})
    return {"cpus": 1, "omp_threads": os.environ.get("OMP_NUM_THREADS")}
