"""Robot self-filter: cloud points on the robot, its gripper or what it holds (no Zenoh).

The scene camera sees the UR5e, its Robotiq 2F-85 and the object the robot carries.  A
measurement of the obstacle box (:mod:`pickassist.perception.obstacle`) made while the arm
is near the box merges them into it.  Every real cell removes the robot from its clouds
before measuring (ROS's ``robot_self_filter``, MoveIt's padded self-filter); this module
does the same for one cloud in the world frame:

1. **Link geometry** (once per process, :func:`link_capsules`; cached as JSON beside the
   URDF cache): every collision element of the cell's robot URDF
   (:func:`pickassist.robot.robot_model`; the airo-models collision meshes, spheres and
   pad boxes) is sampled on its surface in its link's frame (area-weighted, seeded).  Each
   link is covered by ``k`` primitives - k-means clusters of its samples
   (``scipy.cluster.vq.kmeans2``, seeded), one per cluster: the smallest-volume capsule or
   flat-ended cylinder about any of the cluster's three principal axes that covers all
   its samples (radius ``r`` = the largest distance from the axis; a capsule's end points
   pulled in as far as every sample stays under its caps,
   ``t0 = min_i (s_i + sqrt(r^2 - rho_i^2))``, ``t1 = max_i (s_i - sqrt(r^2 - rho_i^2))``,
   ``s_i``, ``rho_i`` the sample's axial and radial coordinates).  ``k`` is the smallest of
   1..4 whose overshoot (95th percentile of the distance from the primitives' outer
   surface to the link's surface samples) is at most ``fit_tol``, else the best of them.
   Measured: 32 primitives; overshoot <= 10 mm on the fingers and knuckles, up to 23 mm
   on the gripper's base and 31 mm on the arm's round link housings.
2. **Link poses** at the robot state's joints and gripper opening: one
   ``pybullet.getLinkStates`` call in a DIRECT client (:class:`~pickassist.robot.UR5eArm`),
   ~0.3 ms.
3. **Distances** with numpy (:func:`_within`): a point is the robot's if it lies within
   ``margin`` of a primitive.  Capsule distance ``|p - A - t (B - A)| - r`` with
   ``t = clip((p - A).(B - A) / |B - A|^2, 0, 1)``; cylinder distance
   ``sqrt(max(rho - r, 0)^2 + max(-s, s - L, 0)^2)``.  Points outside the robot's bounding
   box, then outside each culling group's (an arm link, or the whole gripper), grown by
   the margin, are never computed.
4. **Held object** (``robot/state`` ``held_object``): a box in the TCP frame (x across the
   fingers, y along the jaws, z the approach).  Its size is the object's
   (:func:`pickassist.perception.lift.object_shapes`, the shapes the world draws); where
   the object sits along z is only known to within the grasp rule of
   :class:`~pickassist.perception.grasp.GraspDetector` (the TCP between the object's
   mid-height and 4 mm below its top), so the box spans z in ``[-h/2, h - 0.004]``, the
   union of those placements.  Along the jaws a rod (the screwdriver) may be held anywhere
   on its length: it spans its whole length to either side of the TCP.

Representation chosen by measurement (2 cores shared with other jobs, load 4-5; the
scene camera's 320 x 240 cloud cropped to the workspace, ~41 000 points, arm over the box
holding the screw box): the primitives evaluated with numpy take 6-9 ms per cloud
(``benchmarks/bench_self_filter.py`` gives p50 / p99), forward kinematics included;
pybullet ``getClosestPoints`` between a probe sphere moved to each point and the robot
took ~100 us per point: ~4 s per cloud, ~1.5 s even for the ~15 000 points inside the
robot's bounding box.  A KD-tree over spheres placed on the surface samples (1-2 cm
voxels) took 43-111 ms.

:class:`RobotStateHistory` keeps the last seconds of ``robot/state`` messages and picks,
by message stamps only (DESIGN section 3), the one nearest a frame's stamp.
"""

from __future__ import annotations

import bisect
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from pickassist.bus.keys import key_for

__all__ = ["Capsule", "HeldBox", "RobotPose", "RobotSelfFilter", "RobotStateHistory", "held_box",
           "link_capsules"]

ROBOT_STATE_KEY = key_for("robot_state")


# --------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class Capsule:
    """A capsule in a link's frame: the points within ``radius`` of the segment ``[a, b]``.

    With ``rounded=False`` the ends are flat: a cylinder of that radius from ``a`` to ``b``.

    Attributes
    ----------
    link : str
        URDF link name.
    a, b : ndarray (3,)
        Segment end points in the link frame (m); ``a == b`` is a sphere.
    radius : float
    """

    link: str
    a: np.ndarray
    b: np.ndarray
    radius: float
    rounded: bool = True


def _rpy_matrix(rpy) -> np.ndarray:
    """URDF ``rpy`` (fixed-axis roll, pitch, yaw): R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _sample_triangles(v: np.ndarray, f: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform over a triangle mesh's surface (area-weighted, barycentric)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    k = rng.choice(len(f), size=n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1.0  # fold the unit square onto the triangle
    u[flip], w[flip] = 1.0 - u[flip], 1.0 - w[flip]
    return a[k] + u[:, None] * (b[k] - a[k]) + w[:, None] * (c[k] - a[k])


def _element_samples(geom: ET.Element, n: int, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Surface samples of one URDF ``<geometry>`` child in its own frame, and its surface area."""
    if geom.tag == "sphere":
        r = float(geom.get("radius"))
        d = rng.normal(size=(n, 3))
        return r * d / np.linalg.norm(d, axis=1, keepdims=True), 4.0 * np.pi * r * r
    if geom.tag == "box":
        s = np.array([float(x) for x in geom.get("size").split()])
        h = s / 2.0
        # a box's 12 triangles, sampled like any mesh
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * h
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        f = np.array([t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))])
        return _sample_triangles(corners, f, n, rng), 2.0 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
    if geom.tag == "cylinder":
        r, ln = float(geom.get("radius")), float(geom.get("length"))
        ang = rng.random(n) * 2 * np.pi
        return np.column_stack([r * np.cos(ang), r * np.sin(ang), (rng.random(n) - 0.5) * ln]), 2 * np.pi * r * ln
    if geom.tag == "mesh":
        import open3d as o3d  # reads the OBJ files (imported on first use)

        mesh = o3d.io.read_triangle_mesh(geom.get("filename"))
        v = np.asarray(mesh.vertices, float)
        f = np.asarray(mesh.triangles, np.int64)
        if geom.get("scale"):
            v = v * np.array([float(x) for x in geom.get("scale").split()])
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        area = float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
        return _sample_triangles(v, f, n, rng), area
    raise ValueError(f"unsupported URDF collision geometry <{geom.tag}>")


def _link_surface_samples(urdf_path: str, density: float, seed: int) -> dict[str, np.ndarray]:
    """Link name -> surface samples (N, 3) of all its collision elements, in the link frame."""
    rng = np.random.default_rng(seed)
    out: dict[str, list] = {}
    for link in ET.parse(urdf_path).getroot().findall("link"):
        for col in link.findall("collision"):
            geom = col.find("geometry")[0]
            # a first small draw gives the area; then the element gets density * area samples
            _, area = _element_samples(geom, 8, rng)
            pts, _ = _element_samples(geom, max(200, int(density * area)), rng)
            org = col.find("origin")
            xyz = np.zeros(3) if org is None else np.array([float(x) for x in org.get("xyz", "0 0 0").split()])
            rpy = np.zeros(3) if org is None else np.array([float(x) for x in org.get("rpy", "0 0 0").split()])
            out.setdefault(link.get("name"), []).append(pts @ _rpy_matrix(rpy).T + xyz)
    return {k: np.vstack(v) for k, v in out.items()}


def _fit_capsule(p: np.ndarray, rounded: bool = True, axis: int = 0) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """Smallest-radius capsule (or flat-ended cylinder) about one principal axis of ``p`` covering every point."""
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    u = vt[axis]
    s = (p - c) @ u
    rho = np.linalg.norm((p - c) - s[:, None] * u, axis=1)
    r = float(rho.max())
    if not rounded:
        return c + float(s.min()) * u, c + float(s.max()) * u, r, False
    # caps: a sample at (s_i, rho_i) is covered by the cap at t0 if (s_i - t0)^2 + rho_i^2 <= r^2
    reach = np.sqrt(np.maximum(r * r - rho * rho, 0.0))
    t0, t1 = float(np.min(s + reach)), float(np.max(s - reach))
    if t0 > t1:  # the caps overlap: a sphere does
        t0 = t1 = 0.5 * (t0 + t1)
        r = float(np.max(np.linalg.norm(p - (c + t0 * u), axis=1)))
    return c + t0 * u, c + t1 * u, r, True


def _volume(f: tuple) -> float:
    """Volume of a fitted capsule or cylinder: pi r^2 L (+ 4/3 pi r^3 for the caps)."""
    a, b, r, rounded = f
    return float(np.pi * r * r * np.linalg.norm(b - a) + (4.0 / 3.0 * np.pi * r ** 3 if rounded else 0.0))


def _fit_primitive(p: np.ndarray) -> tuple:
    """The smallest-volume capsule or cylinder about any of the three principal axes of ``p``.

    A short, fat housing (a UR joint) has its axis along the smallest principal axis, a
    tube along the largest: all three are tried.
    """
    return min((_fit_capsule(p, rd, ax) for rd in (True, False) for ax in range(3)), key=_volume)


def _capsule_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float, rounded: bool = True) -> np.ndarray:
    """Signed distance of each point to a capsule (or flat-ended cylinder): negative inside.

    Capsule: ``|p - a - t (b - a)| - r`` with ``t = clip((p - a).(b - a) / |b - a|^2, 0, 1)``.
    Cylinder: ``sqrt(max(rho - r, 0)^2 + max(-s, s - L, 0)^2)`` with ``s`` the axial
    coordinate from ``a``, ``rho`` the distance from the axis and ``L = |b - a|``.
    """
    ab = b - a
    ll = float(ab @ ab)
    d = p - a
    if ll < 1e-12:
        return np.linalg.norm(d, axis=1) - r
    if rounded:
        t = np.clip(d @ ab / ll, 0.0, 1.0)
        return np.linalg.norm(d - t[:, None] * ab, axis=1) - r
    length = np.sqrt(ll)
    s = d @ (ab / length)
    rho = np.sqrt(np.maximum(np.einsum("ij,ij->i", d, d) - s * s, 0.0))
    er = np.maximum(rho - r, 0.0)
    es = np.maximum(np.maximum(-s, s - length), 0.0)
    out = np.sqrt(er * er + es * es)
    inside = out == 0.0
    out[inside] = -np.minimum(np.minimum(r - rho[inside], s[inside]), length - s[inside])
    return out


def _overshoot(caps: list[tuple], samples: np.ndarray, rng: np.random.Generator, n: int = 1500) -> float:
    """95th percentile of how far the capsules' outer surface lies from the link's surface (m)."""
    from scipy.spatial import cKDTree

    probes = []
    for a, b, r, rounded in caps:
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        t = rng.random(n)[:, None]
        pr = a + t * (b - a) + r * d  # rounded: on the capsule's surface (side and caps)
        if not rounded:
            # cylinder: its side and its two flat ends (points of the discs)
            u = (b - a) / max(np.linalg.norm(b - a), 1e-12)
            radial = d - (d @ u)[:, None] * u
            nr = np.linalg.norm(radial, axis=1, keepdims=True)
            radial = radial / np.maximum(nr, 1e-12)
            side = a + t * (b - a) + r * radial
            disc = np.where(rng.random(n)[:, None] < 0.5, a, b) + np.sqrt(rng.random(n))[:, None] * r * radial
            pr = np.vstack([side, disc])
        probes.append(pr)
    pr = np.vstack(probes)
    inside_other = np.zeros(len(pr), bool)
    for a, b, r, rounded in caps:  # inside another one: not on the union's outer surface
        inside_other |= _capsule_distance(pr, a, b, r - 1e-4, rounded) < 0.0
    outer = pr[~inside_other]
    if len(outer) == 0:
        return 0.0
    dd, _ = cKDTree(samples).query(outer, k=1)
    return float(np.quantile(dd, 0.95))


_CAPSULES: dict = {}


def link_capsules(urdf_path: str | None = None, fit_tol: float = 0.01, max_per_link: int = 4,
                  density: float = 40000.0, seed: int = 0) -> tuple[list[Capsule], dict]:
    """Capsules covering every link's collision geometry (see the module docstring, step 1).

    Parameters
    ----------
    urdf_path : str, optional
        Robot URDF; default the cell's UR5e + 2F-85 (:func:`pickassist.robot.cell_robot_urdf`).
    fit_tol : float
        Largest accepted overshoot (m) of a link's capsules beyond its surface.
    max_per_link : int
        Most capsules per link.
    density : float
        Surface samples per square metre.
    seed : int
        Seed of the surface sampling and the k-means.

    Returns
    -------
    capsules : list of Capsule
    overshoot : dict of str to float
        Per link, the overshoot (m) of the accepted fit.
    """
    from scipy.cluster.vq import kmeans2

    if urdf_path is None:
        from pickassist.robot import cell_robot_urdf

        urdf_path = cell_robot_urdf()
    key = (urdf_path, fit_tol, max_per_link, density, seed)
    if key in _CAPSULES:
        return _CAPSULES[key]
    cached = _read_cache(urdf_path, key[1:])
    if cached is not None:
        _CAPSULES[key] = cached
        return cached
    rng = np.random.default_rng(seed)
    caps: list[Capsule] = []
    over: dict[str, float] = {}
    for link, pts in _link_surface_samples(urdf_path, density, seed).items():
        best = None
        for k in range(1, max_per_link + 1):
            if k == 1:
                groups = [pts]
            else:
                _, lab = kmeans2(pts, k, minit="++", seed=int(rng.integers(1 << 31)))
                groups = [pts[lab == j] for j in range(k) if np.sum(lab == j) >= 4]
            # per cluster a capsule or a flat-ended cylinder (UR link housings are cylinders
            # with flat ends: a capsule's caps overshoot them by a radius)
            fit = [_fit_primitive(g) for g in groups]
            o = _overshoot(fit, pts, rng)
            if best is None or o < best[1]:
                best = (fit, o)
            if o <= fit_tol:
                break
        fit, o = best
        over[link] = o
        caps.extend(Capsule(link, a, b, r, rd) for a, b, r, rd in fit)
    _CAPSULES[key] = (caps, over)
    _write_cache(urdf_path, key[1:], caps, over)
    return caps, over


def _cache_path(urdf_path: str, params: tuple):
    """JSON file of a fit, named by the digest of the URDF's text and the fit's parameters."""
    import hashlib
    from pathlib import Path

    from pickassist.paths import cache_dir

    text = Path(urdf_path).read_bytes() + repr(params).encode()
    return cache_dir() / f"capsules_{hashlib.sha256(text).hexdigest()[:16]}.json"


def _read_cache(urdf_path: str, params: tuple):
    """A fit stored by an earlier process (the fit takes 3-5 s), or None."""
    import json

    path = _cache_path(urdf_path, params)
    try:
        doc = json.loads(path.read_text())
        caps = [Capsule(c["link"], np.array(c["a"]), np.array(c["b"]), float(c["radius"]), bool(c["rounded"]))
                for c in doc["capsules"]]
        return caps, {k: float(v) for k, v in doc["overshoot"].items()}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _write_cache(urdf_path: str, params: tuple, caps: list, over: dict) -> None:
    import json

    from pickassist.paths import write_atomic

    path = _cache_path(urdf_path, params)
    doc = {"capsules": [{"link": c.link, "a": c.a.tolist(), "b": c.b.tolist(), "radius": c.radius,
                         "rounded": c.rounded} for c in caps], "overshoot": over}
    try:
        write_atomic(path, json.dumps(doc))
    except OSError:
        pass  # no cache: the next process fits again


# ------------------------------------------------------------------------ held object
@dataclass(frozen=True)
class HeldBox:
    """The held object's volume as a box in the TCP frame.

    Attributes
    ----------
    center : ndarray (3,)
        Box centre in the TCP frame (m).
    half : ndarray (3,)
        Half extents along TCP x (across the fingers), y (along the jaws), z (approach).
    """

    center: np.ndarray
    half: np.ndarray


def held_box(name: str, width: float) -> HeldBox:
    """Where ``name`` can be in the TCP frame when the gripper holds it open ``width`` m.

    The object's size is the world's (:func:`pickassist.perception.lift.object_shapes`).
    Its vertical extent ``h`` (as it rests on the table, grasped top-down) lies along the
    approach axis over ``z in [-h/2, h - 0.004]`` (the grasp detector's TCP heights, from
    mid-height to 4 mm below the top).  Across the fingers it spans ``max(width, d)``
    with ``d`` its side nearer the opening; along the jaws its other horizontal side, or
    for a rod its whole length to either side (it may be held anywhere along it).

    Raises
    ------
    KeyError
        If the object has no known shape.
    """
    from pickassist.perception.lift import object_shapes

    s = object_shapes(name)
    if s["kind"] == "box":
        lx, ly, h = (float(v) for v in s["size"])
        across, along = sorted((lx, ly), key=lambda v: abs(v - width))
        half_y = along / 2.0
    elif s["kind"] == "cylinder":  # standing on its end (the cloth's corner handle)
        across = along = 2.0 * float(s["radius"])
        h = float(s["length"])
        half_y = along / 2.0
    elif s["kind"] == "screwdriver":  # lying along its axis: handle + shaft
        (hr, hl), (_, sl) = s["handle"], s["shaft"]
        across = h = 2.0 * float(hr)
        half_y = float(hl + sl)
    else:  # pragma: no cover - object_shapes only returns the kinds above
        raise KeyError(f"no held-object model for {name!r}")
    z0, z1 = -h / 2.0, h - 0.004
    return HeldBox(np.array([0.0, 0.0, (z0 + z1) / 2.0]),
                   np.array([max(width, across) / 2.0, half_y, (z1 - z0) / 2.0]))


# ------------------------------------------------------------------------ robot state
@dataclass(frozen=True)
class RobotPose:
    """What the self-filter needs of one ``robot/state`` message.

    Attributes
    ----------
    stamp_ns, seq : int
    joints : ndarray (6,)
        Arm joint angles (rad).
    gripper_width : float
        Opening between the pads (m).
    held_object : str or None
    key : str
        The message's key (for the ``inputs`` of the obstacle message).
    """

    stamp_ns: int
    seq: int
    joints: np.ndarray
    gripper_width: float
    held_object: str | None = None
    key: str = ROBOT_STATE_KEY

    @classmethod
    def from_message(cls, msg: dict, key: str = ROBOT_STATE_KEY) -> "RobotPose":
        """From a decoded ``robot/state`` message (schema ``robot_state``)."""
        return cls(int(msg["stamp_ns"]), int(msg.get("seq", 0)),
                   np.asarray(msg["joints"]["positions"][:6], float),
                   float(msg["gripper"]["width"]), msg.get("held_object"), key)


class RobotStateHistory:
    """The last ``horizon_ns`` of robot states, looked up by stamp.

    Parameters
    ----------
    horizon_ns : int
        States older than this behind the newest one are dropped.
    max_gap_ns : int
        :meth:`nearest` returns nothing when the nearest state is further than this from
        the asked stamp (the robot's state at that time is not known).
    """

    def __init__(self, horizon_ns: int = 2_000_000_000, max_gap_ns: int = 500_000_000):
        self.horizon_ns = int(horizon_ns)
        self.max_gap_ns = int(max_gap_ns)
        self._stamps: list[int] = []
        self._poses: list[RobotPose] = []

    def __len__(self) -> int:
        return len(self._poses)

    def add(self, msg: dict, key: str = ROBOT_STATE_KEY) -> RobotPose:
        """Keep one ``robot/state`` message (in stamp order; late ones are placed where they belong)."""
        pose = RobotPose.from_message(msg, key)
        i = bisect.bisect_right(self._stamps, pose.stamp_ns)
        self._stamps.insert(i, pose.stamp_ns)
        self._poses.insert(i, pose)
        cut = bisect.bisect_left(self._stamps, self._stamps[-1] - self.horizon_ns)
        if cut:
            del self._stamps[:cut], self._poses[:cut]
        return pose

    def nearest(self, stamp_ns: int) -> RobotPose | None:
        """The state whose stamp is nearest ``stamp_ns`` (the earlier one on a tie), or None."""
        if not self._stamps:
            return None
        i = bisect.bisect_left(self._stamps, int(stamp_ns))
        cands = [j for j in (i - 1, i) if 0 <= j < len(self._stamps)]
        j = min(cands, key=lambda k: (abs(self._stamps[k] - int(stamp_ns)), k))
        if abs(self._stamps[j] - int(stamp_ns)) > self.max_gap_ns:
            return None
        return self._poses[j]

    def for_frame(self, frame_msg: dict) -> RobotPose | None:
        """The state a camera frame shows: the ``robot/state`` its ``inputs`` name (a
        simulated camera renders the newest state it has received, which under load was
        31-130 ms from the frame's stamp, and the arm left unfiltered was measured as a
        0.55 m tall obstacle: a covering run's protective stop), else the one nearest its
        stamp (:meth:`nearest`; a real camera names none).

        Raises
        ------
        KeyError
            The frame names a state this history does not hold (not arrived yet, or
            older than the horizon): the arm in it cannot be told from an obstacle.
        """
        named = [int(i["seq"]) for i in frame_msg.get("inputs") or ()
                 if str(i.get("key", "")).endswith(ROBOT_STATE_KEY)]
        if not named:
            return self.nearest(int(frame_msg["stamp_ns"]))
        for pose in reversed(self._poses):
            if pose.seq == named[-1]:
                return pose
        raise KeyError(f"robot/state seq {named[-1]}")


# ------------------------------------------------------------------------- the filter
def _within(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray, rounded: np.ndarray,
            margin: float) -> np.ndarray:
    """True for each point (M, 3) within ``margin`` of any of K capsules / cylinders (broadcast M x K).

    With ``d = p - a``, axial ``s = d . u`` (``u`` the unit axis, ``L`` the length) and
    ``|d|^2``: capsule distance ``sqrt(|d|^2 - 2 t s + t^2) - r`` with ``t = clip(s, 0, L)``;
    cylinder distance ``sqrt(max(rho - r, 0)^2 + max(-s, s - L, 0)^2)``, ``rho^2 = |d|^2 - s^2``
    (as :func:`_capsule_distance`, for many capsules in one pass).
    """
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    u = ab / np.where(length > 1e-9, length, 1.0)[:, None]  # a sphere (L = 0): u = 0, s = 0
    d = p[:, None, :] - a[None, :, :]
    s = np.einsum("mkj,kj->mk", d, u)
    dd = np.einsum("mkj,mkj->mk", d, d)
    t = np.clip(s, 0.0, length)
    cap = np.sqrt(np.maximum(dd - 2.0 * t * s + t * t, 0.0)) - r
    er = np.maximum(np.sqrt(np.maximum(dd - s * s, 0.0)) - r, 0.0)
    es = np.maximum(np.maximum(-s, s - length), 0.0)
    cyl = np.sqrt(er * er + es * es)
    return np.any(np.where(rounded, cap, cyl) <= margin, axis=1)


def _quat_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (K, 3, 3) of unit quaternions (K, 4) in x, y, z, w order."""
    x, y, z, w = np.asarray(q, float).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


class RobotSelfFilter:
    """Mask of the cloud points on the robot, its gripper and the object it holds.

    Parameters
    ----------
    margin : float
        Points within this distance (m) of the robot's capsules or the held object's box
        are the robot's: it covers the depth noise, the 1 mm depth quantisation and the
        arm's motion between the robot state's stamp and the frame's (1 m/s for 10 ms).
    fit_tol : float
        See :func:`link_capsules`.
    seed : int
        Seed of the capsule fit.
    """

    def __init__(self, margin: float = 0.025, fit_tol: float = 0.01, seed: int = 0):
        from pickassist.robot import UR5eArm

        self.margin = float(margin)
        self.arm = UR5eArm()
        caps, self.overshoot = link_capsules(self.arm.model.urdf_path, fit_tol=fit_tol, seed=seed)
        self.capsules = caps
        links = sorted({c.link for c in caps}, key=lambda n: self.arm.link_index[n])
        self._links = links
        self._link_ids = [self.arm.link_index[n] for n in links]
        row = {n: i for i, n in enumerate(links)}
        self._cap_link = np.array([row[c.link] for c in caps])
        self._a = np.array([c.a for c in caps])
        self._b = np.array([c.b for c in caps])
        self._r = np.array([c.radius for c in caps])
        self._rounded_arr = np.array([c.rounded for c in caps])
        # culling groups: each arm link alone, the gripper's 20-odd small capsules together
        by_group: dict[str, list[int]] = {}
        for i, c in enumerate(caps):
            by_group.setdefault("gripper" if c.link.startswith("gripper_") else c.link, []).append(i)
        self._groups = [np.array(v) for v in by_group.values()]

    def close(self) -> None:
        self.arm.close()

    def link_frames(self, joints, gripper_width: float) -> tuple[np.ndarray, np.ndarray]:
        """World rotation (L, 3, 3) and position (L, 3) of the capsule-bearing links."""
        import pybullet as pb

        arm = self.arm
        arm.set_joints(np.asarray(joints, float)[:6])
        if abs(arm.gripper_width - float(gripper_width)) > 1e-5:
            arm.set_gripper(gripper_width)
        states = pb.getLinkStates(arm.body, self._link_ids, computeForwardKinematics=1,
                                  physicsClientId=arm.cid)
        pos = np.array([s[4] for s in states])
        return _quat_matrices(np.array([s[5] for s in states])), pos

    def world_capsules(self, joints, gripper_width: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """End points A, B (K, 3) and radii (K,) of the capsules at the given state."""
        rot, pos = self.link_frames(joints, gripper_width)
        r, p = rot[self._cap_link], pos[self._cap_link]
        a = np.einsum("kij,kj->ki", r, self._a) + p
        b = np.einsum("kij,kj->ki", r, self._b) + p
        return a, b, self._r

    def mask(self, points: np.ndarray, joints, gripper_width: float,
             held_object: str | None = None) -> np.ndarray:
        """True for each point (N, 3, world frame) within ``margin`` of the robot or what it holds.

        Parameters
        ----------
        points : ndarray (N, 3)
        joints : array_like (6,)
            Arm joints (rad).
        gripper_width : float
            Pad opening (m).
        held_object : str, optional
            The object in the gripper (``robot/state`` ``held_object``); unknown names
            are ignored.
        """
        pts = np.asarray(points, float)
        out = np.zeros(len(pts), bool)
        if len(pts) == 0:
            return out
        a, b, r = self.world_capsules(joints, gripper_width)
        m = self.margin
        reach = r + m
        lo = np.minimum(a, b) - reach[:, None]
        hi = np.maximum(a, b) + reach[:, None]
        # Culling on contiguous coordinate columns: comparisons of an (N, 3) array reduced
        # with all(axis=1) cost ~10x more (measured: 50 ms against 3 ms per 41 000 points).
        x, y, z = (np.ascontiguousarray(pts[:, i]) for i in range(3))
        glo, ghi = lo.min(axis=0), hi.max(axis=0)
        cand = np.flatnonzero((x >= glo[0]) & (x <= ghi[0]) & (y >= glo[1]) & (y <= ghi[1])
                              & (z >= glo[2]) & (z <= ghi[2]))
        # float32 for the distances (0.1 um at 2 m): half the memory traffic of the M x K arrays
        sub = pts[cand].astype(np.float32)
        hit = np.zeros(len(cand), bool)

        def box_sel(idx, cols, lo_, hi_):
            cx, cy, cz = cols
            return idx[(cx >= lo_[0]) & (cx <= hi_[0]) & (cy >= lo_[1]) & (cy <= hi_[1])
                       & (cz >= lo_[2]) & (cz <= hi_[2])]

        every = np.arange(len(cand))
        cols = (x[cand], y[cand], z[cand])
        for g in self._groups:  # cull to each group's box, then all its capsules at once
            gsel = box_sel(every, cols, lo[g].min(axis=0), hi[g].max(axis=0))
            if len(gsel):
                hit[gsel] |= _within(sub[gsel], a[g].astype(np.float32), b[g].astype(np.float32),
                                     r[g].astype(np.float32), self._rounded_arr[g], m)
        out[cand[hit]] = True
        if held_object is not None:
            try:
                hb = held_box(held_object, gripper_width)
            except KeyError:  # an object without a shape: only the robot is filtered
                hb = None
            if hb is not None:
                tcp_p, tcp_q = self.arm.link_pose("tcp")
                rot = _quat_matrices(tcp_q[None])[0]
                # cull to the box's bounding sphere, then the distance to the box in the TCP frame
                rad = float(np.linalg.norm(np.abs(hb.center) + hb.half)) + m
                near = np.flatnonzero((np.abs(x - tcp_p[0]) <= rad) & (np.abs(y - tcp_p[1]) <= rad)
                                      & (np.abs(z - tcp_p[2]) <= rad))
                local = (pts[near] - tcp_p) @ rot - hb.center
                excess = np.maximum(np.abs(local) - hb.half, 0.0)
                out[near[np.einsum("ij,ij->i", excess, excess) <= m * m]] = True
        return out
