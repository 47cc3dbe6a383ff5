"""When each simulated camera takes its next frame.

Real cameras run on their own clocks: the hand camera does not wait for the scene camera.
The simulated world renders a camera's frame in that camera's own worker process, so a
camera whose render takes long delays only its own frames.  Before this, both cameras
were rendered together each tick and every hand frame waited for the slower of the two:
under a covering run's load a hand frame left the world ~107 ms (p50) after the state it
shows, one full tick (``run.mcap`` of series final8, OHTR seed 0: 179 frames, stamp to
recorder p50 107 / p90 146 ms, one every 108 ms).
"""

from __future__ import annotations

from typing import Callable

__all__ = ["FrameClock"]


class FrameClock:
    """Per-camera frame schedule at a fixed rate each, without drift and without bursts.

    Parameters
    ----------
    fps : dict of str to float
        Frame rate asked for, per camera.

    Notes
    -----
    A camera is due at ``t_k = t_0 + k / fps`` (no drift: a late frame does not move the
    following ones).  A camera still busy with its last frame at ``t_k`` takes its frame as
    soon as it is free.  When it has fallen a whole period behind, the next frame is
    ``period / 4`` after this one instead of at once, so a camera slower than its rate
    leaves the cores a gap between frames rather than rendering back to back.
    """

    def __init__(self, fps: dict[str, float]):
        if not fps:
            raise ValueError("no cameras")
        self.period_ns = {name: int(round(1e9 / float(f))) for name, f in fps.items()}
        self._next_ns: dict[str, int] = {}

    def due(self, now_ns: int, idle: Callable[[str], bool] = lambda name: True) -> list[str]:
        """The cameras that take a frame at ``now_ns`` (and are marked as taken).

        ``idle(name)`` says whether camera ``name`` can start a frame now.
        """
        out = []
        for name, period in self.period_ns.items():
            nxt = self._next_ns.get(name)
            if (nxt is not None and now_ns < nxt) or not idle(name):
                continue
            out.append(name)
            follow = (now_ns if nxt is None else nxt) + period
            self._next_ns[name] = follow if follow > now_ns else now_ns + period // 4
        return out
