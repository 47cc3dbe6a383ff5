"""The Robotiq 2F-85 as bounding polytopes in the TCP frame, for grasp collision checks.

:class:`GripperModel` is step 5 of :mod:`~pickassist.perception.grasp` (TC-GPD): built
from the airo-models URDF's link collision meshes, one k-DOP per link at each of a
table of openings, and cached on disk (:func:`gripper_model`), since building it takes
0.57 s of CPU at every service start.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np

from pickassist.paths import cache_dir, write_atomic

__all__ = ["GripperModel", "gripper_model"]

_DOP_DIRS = np.array([d for d in ((i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1))
                      if any(d)], float)
_DOP_DIRS /= np.linalg.norm(_DOP_DIRS, axis=1, keepdims=True)


@dataclass(frozen=True)
class GripperModel:
    """The 2F-85 as bounding polytopes in the TCP frame (x closing, y along the pads' width, z approach).

    Built by :meth:`from_robot` from the airo-models URDF: for a table of openings, the
    gripper alone is posed by pybullet forward kinematics (mimic joints spread with the
    URDF multipliers) and every link's collision mesh vertices (``getMeshData``, the
    pads' boxes by their corners) are taken to the TCP frame; each link, swept along the
    approach by ``approach`` metres (its vertices and the vertices moved back along -z),
    is bounded by a k-DOP (Klosowski et al. 1998) whose directions are the 26 of a cube
    and the link's own hull facet normals (coarsened), kept as half-spaces
    ``A x + b <= 0``.  A wrist column over the palm stands for the arm.
    """

    openings: np.ndarray            # (K,)
    hulls: tuple                    # K tuples of ((F_i, 4) planes [A | b], box lo, box hi)
    lowest: np.ndarray              # (K,) largest TCP-frame z of any vertex (the fingertips)
    pad_half_width: float           # along y
    pad_z: tuple[float, float]      # pad extent along the approach (TCP frame z)
    max_opening: float
    approach: float

    @classmethod
    def from_robot(cls, approach: float = 0.10) -> "GripperModel":
        import pybullet as pb
        from scipy.spatial import ConvexHull

        from pickassist.robot.model import GRIPPER_PREFIX, gripper_urdf_path, robot_model

        m = robot_model()
        cid = pb.connect(pb.DIRECT)
        try:
            body = pb.loadURDF(gripper_urdf_path(), useFixedBase=True, physicsClientId=cid)
            nj = pb.getNumJoints(body, physicsClientId=cid)
            idx = {pb.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j for j in range(nj)}
            mult = {idx[m.finger_joint[len(GRIPPER_PREFIX):]]: 1.0}
            mult.update({idx[k[len(GRIPPER_PREFIX):]]: v for k, v in m.mimic.items()})
            pads = (idx["left_inner_finger_pad_joint"], idx["right_inner_finger_pad_joint"])
            meshes = {}
            for j in range(nj):
                n, verts = pb.getMeshData(body, j, physicsClientId=cid)
                if n:
                    meshes[j] = np.asarray(verts, float)
            openings = np.linspace(0.0, m.max_opening, 18)
            hulls, lowest = [], []
            pad_info = None
            sweep = np.array([0.0, 0.0, -approach])
            for w in openings:
                a = m.finger_angle(w)
                for j, k in mult.items():
                    pb.resetJointState(body, j, k * a, physicsClientId=cid)
                parts = []
                for j in range(nj):
                    if j in meshes:
                        # mesh vertices are in the link's inertial frame
                        ls = pb.getLinkState(body, j, computeForwardKinematics=True, physicsClientId=cid)
                        r = np.array(pb.getMatrixFromQuaternion(ls[1])).reshape(3, 3)
                        v = meshes[j] @ r.T + np.asarray(ls[0])
                    elif j in pads:
                        lo, hi = (np.array(x) for x in pb.getAABB(body, j, physicsClientId=cid))
                        v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                      for z in (lo[2], hi[2])])
                        if w == openings[-1] and pad_info is None:
                            pad_info = (float((hi[1] - lo[1]) / 2), (float(lo[2] - m.tcp_offset[2]),
                                                                     float(hi[2] - m.tcp_offset[2])))
                    else:
                        continue
                    parts.append(v - m.tcp_offset)
                low = max(float(v[:, 2].max()) for v in parts)
                top = min(float(v[:, 2].min()) for v in parts)
                h = 0.045
                parts.append(np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (top - 0.25, top)]))
                eqs = []
                for v in parts:
                    pts = np.vstack([v, v + sweep])
                    lo, hi = pts.min(axis=0), pts.max(axis=0)
                    # a k-DOP with data-adaptive directions (Klosowski et al. 1998): the 26
                    # axis, edge and corner directions of a cube plus the link's own convex
                    # hull facet normals, coarsened to ~7 deg; each plane is pushed out to
                    # the support of the vertices, so the polytope contains the hull
                    hn = ConvexHull(pts).equations[:, :3]
                    hn = np.unique(np.round(hn * 8.0), axis=0)
                    hn = hn[np.linalg.norm(hn, axis=1) > 0]
                    dirs = np.vstack([_DOP_DIRS, hn / np.linalg.norm(hn, axis=1, keepdims=True)])
                    planes = np.column_stack([dirs, -(pts @ dirs.T).max(axis=0)])
                    eqs.append((planes, lo, hi))
                hulls.append(tuple(eqs))
                lowest.append(low)
        finally:
            pb.disconnect(cid)
        return cls(openings, tuple(hulls), np.array(lowest), pad_info[0], pad_info[1], float(m.max_opening),
                   float(approach))

    @cached_property
    def reach(self) -> float:
        """Largest horizontal distance (m) from the TCP axis of any hull's bounding box, at any opening."""
        r = 0.0
        for eqs in self.hulls:
            for _planes, lo, hi in eqs:
                r = max(r, float(np.hypot(max(abs(lo[0]), abs(hi[0])), max(abs(lo[1]), abs(hi[1])))))
        return r

    def index(self, opening: float) -> int:
        """Index of the table opening nearest above ``opening`` (conservative)."""
        k = int(np.searchsorted(self.openings, min(opening, self.openings[-1]) - 1e-9))
        return min(k, len(self.openings) - 1)

    def distance(self, local: np.ndarray, opening: float) -> np.ndarray:
        """Lower bound of the distance (N,) from TCP-frame points to the swept gripper; 0 inside.

        For one convex polytope ``max_f (a_f . p + b_f)`` is the distance to the farthest
        face plane, never more than the Euclidean distance to the polytope.
        """
        if len(local) == 0:
            return np.zeros(0)
        best = np.full(len(local), np.inf)
        for eq, lo, hi in self.hulls[self.index(opening)]:
            # the distance to the polytope's bounding box bounds the distance to it from
            # below; only points within 1 cm of the box need the planes
            d = np.maximum(np.maximum(lo - local, local - hi), 0.0)
            dbox = np.sqrt((d * d).sum(axis=1))
            near = dbox < 0.01
            val = dbox
            if near.any():
                val = dbox.copy()
                val[near] = np.maximum((local[near] @ eq[:, :3].T + eq[:, 3]).max(axis=1), 0.0)
            np.minimum(best, val, out=best)
        return best

    @cached_property
    def boxes(self) -> tuple:
        """The hulls' bounding boxes stacked over the table of openings.

        ``(lo, hi, union_lo, union_hi)``: (K, H, 3) lows and highs of each opening's H
        hulls, (K, 3) lows and highs of their union.
        """
        lo = np.array([[l_ for _e, l_, _h in eqs] for eqs in self.hulls])
        hi = np.array([[h_ for _e, _l, h_ in eqs] for eqs in self.hulls])
        return lo, hi, lo.min(axis=1), hi.max(axis=1)

    def clearances(self, local: np.ndarray, group: np.ndarray, k_open: np.ndarray, cap: float) -> np.ndarray:
        """Per group ``g``: ``min(cap, min distance)`` of its TCP-frame points to the gripper at opening ``k_open[g]``.

        The same lower bound as :meth:`distance`, computed only where it can fall under
        ``cap``, for many grasps at once (``group`` gives each point's grasp, ``k_open``
        each grasp's index in :attr:`openings`).  A point farther than ``cap`` outside
        the union of the hulls' boxes along an axis is at least ``cap`` from every hull
        (each k-DOP has its box's faces among its planes), so it is left out; the rest
        get all boxes at once and the planes where a box is within 1 cm.  Measured on a
        rendered scene frame: 800 points a grasp, 280 of them in the union box + 1 cm, 56
        within 1 cm of a hull's box, 4 of the 12 hulls involved; :meth:`distance` per
        grasp took 1 ms, 60 % of a detection.
        """
        k_open = np.asarray(k_open, np.int64)
        out = np.full(len(k_open), float(cap))
        if len(local) == 0:
            return out
        lo, hi, ulo, uhi = self.boxes
        kp = k_open[group]
        sel = np.all((local >= ulo[kp] - cap) & (local <= uhi[kp] + cap), axis=1)
        local, group, kp = local[sel], group[sel], kp[sel]
        if len(local) == 0:
            return out
        p = local[:, None, :]
        d = np.maximum(np.maximum(lo[kp] - p, p - hi[kp]), 0.0)
        val = (d * d).sum(axis=2)  # squared (the square root only of each point's minimum)
        pi, hj = np.nonzero(val < 0.01 ** 2)
        n_h = lo.shape[1]
        key = kp[pi] * n_h + hj
        for u in np.unique(key):
            at = key == u
            rows, h = pi[at], int(u % n_h)
            eq = self.hulls[int(u // n_h)][h][0]
            val[rows, h] = np.maximum((local[rows] @ eq[:, :3].T + eq[:, 3]).max(axis=1), 0.0) ** 2
        np.minimum.at(out, group, np.sqrt(val.min(axis=1)))
        return out

    def clearance(self, local: np.ndarray, opening: float, cap: float) -> float:
        """``min(cap, min distance)`` of TCP-frame points to the gripper at ``opening`` (one grasp of :meth:`clearances`)."""
        return float(self.clearances(local, np.zeros(len(local), np.int64), [self.index(opening)], cap)[0])


def _gripper_cache_path(approach: float) -> Path:
    """Cache file of the gripper model: named by what it is built from (URDF, meshes, the code, ``approach``)."""
    import inspect

    from airo_models import get_urdf_path

    from pickassist.robot.model import robot_model

    urdf = Path(get_urdf_path("robotiq_2f_85"))
    h = hashlib.sha256()
    h.update(repr(float(approach)).encode())
    h.update(inspect.getsource(GripperModel.from_robot).encode())
    h.update(repr(robot_model()).encode())
    for f in sorted(urdf.parent.parent.rglob("*")):  # the URDF and its meshes
        if f.is_file():
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return cache_dir() / f"gripper-2f85-{h.hexdigest()[:16]}.npz"


def _save_gripper(g: GripperModel, path: Path) -> None:
    planes = [eq for eqs in g.hulls for eq, _l, _h in eqs]
    lo, hi, _ul, _uh = g.boxes
    buf = io.BytesIO()
    np.savez(buf, openings=g.openings, planes=np.vstack(planes), n_planes=np.array([len(p) for p in planes]),
             lo=lo, hi=hi, lowest=g.lowest, pad=np.array([g.pad_half_width, *g.pad_z]),
             scalars=np.array([g.max_opening, g.approach]))
    write_atomic(path, buf.getvalue())  # a concurrent reader sees the old file or the new one


def _load_gripper(path: Path) -> GripperModel:
    with np.load(path, allow_pickle=False) as z:
        planes = np.split(z["planes"], np.cumsum(z["n_planes"])[:-1])
        lo, hi = z["lo"], z["hi"]
        k, n_h = lo.shape[:2]
        hulls = tuple(tuple((planes[i * n_h + j], lo[i, j], hi[i, j]) for j in range(n_h)) for i in range(k))
        pad = z["pad"]
        return GripperModel(z["openings"], hulls, z["lowest"], float(pad[0]), (float(pad[1]), float(pad[2])),
                            float(z["scalars"][0]), float(z["scalars"][1]))


@lru_cache(maxsize=4)
def gripper_model(approach: float) -> GripperModel:
    """:meth:`GripperModel.from_robot`, once per process and cached on disk.

    Building it takes 0.57 s of CPU at every service start (pybullet, the URDF's meshes,
    convex hulls), loading the cache (``$XDG_CACHE_HOME/pickassist``, an ``.npz`` of
    plain arrays) 10 ms.  The file's name is a hash of everything the model is built
    from, so a changed URDF, mesh or builder makes a new one; an unwritable or broken
    cache only means building it.
    """
    try:
        path = _gripper_cache_path(approach)
    except (OSError, RuntimeError):  # RuntimeError: no home directory to cache in
        return GripperModel.from_robot(approach)
    try:
        return _load_gripper(path)
    except (OSError, ValueError, KeyError):
        pass
    g = GripperModel.from_robot(approach)
    try:
        _save_gripper(g, path)
    except OSError:
        pass
    return g
