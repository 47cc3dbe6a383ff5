"""Keep a program's stdout for its own output while C libraries print.

pybullet (b3Warning lines while it loads the UR5's URDF) and open3d print to the C-level
stdout, file descriptor 1, which Python's ``sys.stdout`` redirection does not reach.
"""

from __future__ import annotations

import contextlib
import os
import sys

__all__ = ["c_stdout_to_stderr"]


@contextlib.contextmanager
def c_stdout_to_stderr():
    """Send file descriptor 1 to stderr meanwhile (Python's own prints included)."""
    sys.stdout.flush()
    real = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(real, 1)
        os.close(real)
