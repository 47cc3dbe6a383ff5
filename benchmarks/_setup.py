"""Shared set-up of the perception benchmarks (run as scripts from this folder)."""

from __future__ import annotations

import os


def one_cpu() -> dict:
    """Run on one CPU with one OpenCV thread (the figures are per core); what was set."""
    import cv2

    cv2.setNumThreads(1)
    cpu = sorted(os.sched_getaffinity(0))[0]
    os.sched_setaffinity(0, {cpu})
    return {"cpus": 1, "omp_threads": os.environ.get("OMP_NUM_THREADS")}
