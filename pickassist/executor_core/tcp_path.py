"""A TCP path through corner points, the corners rounded, parameterized by arc length.

A move through a via point (the pick-up's approach then descent, the lift then the move to
the hand) made of straight legs must stop at the corner: a path with a kink has infinite
curvature there, and following it exactly at any speed needs an infinite acceleration.
Rounding each corner with a quadratic Bezier curve, tangent to both legs, gives a path
whose tangent is continuous (G1), so a time-optimal parameterization can carry the TCP
through the corner at a speed the joint accelerations allow, instead of braking to rest
and starting again.

For the corner P_k between legs with unit directions u_in and u_out the blend runs from
A = P_k - d u_in to B = P_k + d u_out,  d = min(r, |leg_in| / 2, |leg_out| / 2)  (the two
blends of a leg never overlap), on the Bezier curve

    b(t) = (1 - t)^2 A + 2 t (1 - t) P_k + t^2 B,   t in [0, 1],

which leaves the legs only inside the blend: before A and after B the path is the
straight legs themselves.  The largest distance of the curve from the corner point is
|P_k - b(1/2)| = d |u_out - u_in| / 4, for a right angle 0.354 d.

The path is held as a dense polyline (points every ``spacing`` metres; on the curve the
chord error is c^2 / (8 rho), 1e-5 m for 2 mm chords c on a 4 cm radius rho) and its
cumulative arc length: the point at a fraction s of the length is one linear
interpolation.  A path whose points all coincide only turns the TCP (length 0), its
orientation slerped over s.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

__all__ = ["TcpPath"]


class TcpPath:
    """Straight legs between ``points``, every inner corner rounded from ``blend`` before it
    to ``blend`` after it.

    Parameters
    ----------
    points : array_like (K, 3)
        Start, corner points, end (m); K >= 2.  Repeated points are dropped.
    orientations : array_like (K, 4)
        TCP orientation (x, y, z, w) at each point; slerped along the path between the
        points' arc-length positions (a corner's is the middle of its blend), eased in and
        out where a corner bounds the turn.
    blend : float
        Largest distance (m) from a corner point at which its blend starts on each leg.
    spacing : float
        Distance (m) between the dense points the path is held as.

    Attributes
    ----------
    length : float
        Arc length (m).
    """

    def __init__(self, points, orientations, blend: float = 0.0, spacing: float = 0.002):
        pts = np.asarray(points, float).reshape(-1, 3)
        ors = np.asarray(orientations, float).reshape(-1, 4)
        if len(pts) != len(ors) or len(pts) < 2:
            raise ValueError("TcpPath: one orientation per point, and at least two points")
        keep = [0] + [k for k in range(1, len(pts)) if np.linalg.norm(pts[k] - pts[k - 1]) > 1e-9]
        self.points = pts[keep]
        if len(keep) == 1:  # the TCP only turns (or stays): the orientation alone moves
            self._dense, self._arc, self.length = np.vstack([pts[0], pts[0]]), np.array([0.0, 1.0]), 0.0
            self._slerp = Slerp([0.0, 1.0], Rotation.from_quat(ors[[0, -1]]))
            self._keys = None
            return
        pts, ors = pts[keep], ors[keep]
        legs = np.diff(pts, axis=0)
        lens = np.linalg.norm(legs, axis=1)
        dirs = legs / lens[:, None]
        pieces = [pts[:1]]
        corner_at = []  # dense index of each corner's blend middle
        start = pts[0]
        for k in range(1, len(pts) - 1):
            d = min(float(blend), lens[k - 1] / 2.0, lens[k] / 2.0)
            a, b = pts[k] - d * dirs[k - 1], pts[k] + d * dirs[k]
            pieces.append(_line(start, a, spacing)[1:])
            at_a = sum(len(x) for x in pieces) - 1
            if d > 0.0:
                curve = _bezier(a, pts[k], b, spacing)
                pieces.append(curve[1:])
                at_a += (len(curve) - 1) // 2
            corner_at.append(at_a)
            start = b
        pieces.append(_line(start, pts[-1], spacing)[1:])
        dense = np.vstack(pieces)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        self.length = float(arc[-1])
        self._dense, self._arc = dense, arc / self.length  # held against the fraction s
        keys = np.concatenate([[0.0], self._arc[corner_at], [1.0]])
        keys, idx = np.unique(keys, return_index=True)  # a corner without blend adds no key twice
        self._slerp = Slerp(keys, Rotation.from_quat(ors[idx]))
        self._keys = keys if len(keys) > 2 else None  # turns that start or stop mid-path

    def position(self, s) -> np.ndarray:
        """TCP position(s) at fraction(s) ``s`` of the arc length (clipped to [0, 1])."""
        s = np.clip(np.asarray(s, float), 0.0, 1.0)
        return np.stack([np.interp(s, self._arc, self._dense[:, j]) for j in range(3)], axis=-1)

    def orientation(self, s) -> np.ndarray:
        """TCP orientation(s) (x, y, z, w) at fraction(s) ``s`` of the arc length."""
        s = np.clip(np.asarray(s, float), 0.0, 1.0)
        if self._keys is not None:
            # a turn that starts or stops at a corner, where the TCP does not rest: eased
            # in and out, x -> 3x^2 - 2x^3 between its keys, so the turning rate (and the
            # wrist's speed) is continuous there; at the path's ends, where the TCP rests,
            # a linear slerp has no step of its own.  (Linear throughout: a pick-up's
            # approach turning until its corner asked 8.7 rad/s^2 of wrist 3 there.)
            k = np.clip(np.searchsorted(self._keys, s, side="right") - 1, 0, len(self._keys) - 2)
            lo, hi = self._keys[k], self._keys[k + 1]
            x = (s - lo) / (hi - lo)
            s = lo + (3.0 * x**2 - 2.0 * x**3) * (hi - lo)
        return self._slerp(s).as_quat()

    def corner_distance(self) -> float:
        """How far (m) the path passes from its corner points: the largest, over the
        corners, of the path's least distance to the corner (0 with no corner)."""
        if len(self.points) < 3:
            return 0.0
        return max(float(np.min(np.linalg.norm(self._dense - p, axis=1))) for p in self.points[1:-1])


def _line(a, b, spacing):
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
    return a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)


def _bezier(a, p, b, spacing):
    # b(t) = (1-t)^2 A + 2t(1-t) P + t^2 B; its length is at most |P-A| + |B-P|
    n = max(2, int(np.ceil((np.linalg.norm(p - a) + np.linalg.norm(b - p)) / spacing)))
    n += n % 2  # an even count puts t = 1/2 on a sample (the corner's orientation key)
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return (1 - t) ** 2 * a + 2 * t * (1 - t) * p + t ** 2 * b
