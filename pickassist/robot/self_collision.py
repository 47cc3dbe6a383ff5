"""Which link pairs of the robot the self-collision check tests (an allowed-collision matrix).

The model is MoveIt's allowed-collision matrix, as its setup assistant derives it: a pair
of links with collision geometry is not checked when it is

- **rigid**: no arm joint moves one relative to the other.  The gripper's links among
  themselves (the fingers against each other and against the gripper's base) and against
  ``wrist_3_link``: their relative poses change with the gripper's opening alone, the
  mechanism's own, never a plan's;
- **adjacent**: parent and child (through links without geometry: ``wrist_3_link`` and
  ``gripper_base_link_inertia``), touching at their joint;
- **never**: apart at every posture and opening of a sampling of the joint range
  (:func:`classify_pairs`: 10 000 postures uniform over the URDF's joint limits and
  openings uniform over the stroke, seed 0, then minimised locally from a pair's 3
  nearest samples): apart everywhere, no deviation from a plan brings them into contact.
  Its least distance found is kept in :data:`NEVER` (a test re-derives it);
- **always**: in contact in every sample (no pair of this model is).

Every other pair is checked (:func:`checked_pairs`, 57 of this model); a pair the
constant does not know (a changed model) is checked.
"""

from __future__ import annotations

import itertools

import numpy as np
import pybullet as pb

__all__ = ["ALWAYS", "NEVER", "checked_pairs", "classify_pairs", "shape_points", "structure"]

NEVER: dict[tuple[str, str], float] = {
    # the wrist's design clearances (each pair moved by one or two joints)
    ("forearm_link", "wrist_2_link"): 0.0062,
    ("wrist_1_link", "wrist_3_link"): 0.0118,
    # the gripper beyond wrist 1 and 2 (0.1: never within 10 cm)
    ("wrist_1_link", "gripper_base_link_inertia"): 0.0359,
    ("wrist_1_link", "gripper_left_outer_knuckle"): 0.0645,
    ("wrist_1_link", "gripper_left_outer_finger"): 0.0643,
    ("wrist_1_link", "gripper_left_inner_finger"): 0.1,
    ("wrist_1_link", "gripper_left_inner_finger_pad"): 0.1,
    ("wrist_1_link", "gripper_left_inner_knuckle"): 0.0882,
    ("wrist_1_link", "gripper_right_outer_knuckle"): 0.0645,
    ("wrist_1_link", "gripper_right_outer_finger"): 0.0643,
    ("wrist_1_link", "gripper_right_inner_finger"): 0.1,
    ("wrist_1_link", "gripper_right_inner_finger_pad"): 0.1,
    ("wrist_1_link", "gripper_right_inner_knuckle"): 0.0882,
    ("wrist_2_link", "gripper_base_link_inertia"): 0.0417,
    ("wrist_2_link", "gripper_left_outer_knuckle"): 0.091,
    ("wrist_2_link", "gripper_left_outer_finger"): 0.0925,
    ("wrist_2_link", "gripper_left_inner_finger"): 0.1,
    ("wrist_2_link", "gripper_left_inner_finger_pad"): 0.1,
    ("wrist_2_link", "gripper_left_inner_knuckle"): 0.0999,
    ("wrist_2_link", "gripper_right_outer_knuckle"): 0.091,
    ("wrist_2_link", "gripper_right_outer_finger"): 0.0925,
    ("wrist_2_link", "gripper_right_inner_finger"): 0.1,
    ("wrist_2_link", "gripper_right_inner_finger_pad"): 0.1,
    ("wrist_2_link", "gripper_right_inner_knuckle"): 0.0999,
}
"""Pairs apart over the whole joint range and stroke, each with its least distance (m)
found (:func:`classify_pairs`; ``tests/test_self_collision.py`` derives them again).  A
constant, as MoveIt keeps its matrix in the SRDF: deriving it takes ~20 s."""

ALWAYS: frozenset = frozenset()
"""Pairs in contact in every sample (none of this model)."""

def structure(arm) -> dict:
    """The model's links with collision geometry and their relations.

    Returns
    -------
    dict
        ``links``: link indices with geometry; ``moved_by``: per link the set of arm
        joints in its chain; ``geo_parent``: per link its nearest ancestor with geometry
        (None: none); ``names``: index -> link name.
    """
    cid, body = arm.cid, arm.body
    n = pb.getNumJoints(body, physicsClientId=cid)
    parent = {i: pb.getJointInfo(body, i, physicsClientId=cid)[16] for i in range(n)}
    links = [i for i in range(-1, n) if pb.getCollisionShapeData(body, i, physicsClientId=cid)]
    moved_by, geo_parent = {}, {}
    for i in links:
        chain, j = set(), i
        while j != -1:
            if j in arm.arm_joints:
                chain.add(j)
            j = parent[j]
        moved_by[i] = chain
        j = parent.get(i)  # (the base link has none)
        while j is not None and j not in links:
            j = parent.get(j)
        geo_parent[i] = j
    names = {v: k for k, v in arm.link_index.items()}
    return {"links": links, "moved_by": moved_by, "geo_parent": geo_parent, "names": names}


def _candidates(s: dict) -> list[tuple[int, int]]:
    """Pairs neither rigid nor adjacent, proximal link first."""
    out = []
    for a, b in itertools.combinations(s["links"], 2):
        if not (s["moved_by"][a] ^ s["moved_by"][b]):
            continue  # rigid: no arm joint between them
        if s["geo_parent"][a] == b or s["geo_parent"][b] == a:
            continue  # adjacent
        out.append((a, b) if len(s["moved_by"][a]) <= len(s["moved_by"][b]) else (b, a))
    return out


def checked_pairs(arm) -> list[tuple[int, int]]:
    """The link pairs (indices, proximal first) the self check tests: neither rigid nor
    adjacent nor in :data:`NEVER` or :data:`ALWAYS`."""
    s = structure(arm)
    skip = set(NEVER) | set(ALWAYS)
    return [(a, b) for a, b in _candidates(s)
            if (s["names"][a], s["names"][b]) not in skip and (s["names"][b], s["names"][a]) not in skip]


def _pair_distance(arm, a: int, b: int, far: float) -> float:
    pts = pb.getClosestPoints(arm.body, arm.body, far, linkIndexA=a, linkIndexB=b, physicsClientId=arm.cid)
    return min((p[8] for p in pts), default=far)


def classify_pairs(arm, samples: int = 10_000, seed: int = 0, far: float = 0.1) -> dict:
    """Sample the joint range and the stroke; classify every pair neither rigid nor adjacent.

    Postures uniform over the URDF's joint limits, openings uniform over the stroke (a
    fixed seed).  A pair never in contact is minimised locally (Nelder-Mead over the six
    joints and the opening, from each of its 3 nearest samples): ``never`` if still apart.
    The arm is left as it was.

    Returns
    -------
    dict
        (link name, link name) -> (class, least distance (m) found, fraction of samples in
        contact); class ``"never"``, ``"always"`` or ``"checked"``.
    """
    from scipy.optimize import minimize

    s = structure(arm)
    names, pairs = s["names"], _candidates(s)
    q_was, w_was = arm.q, arm.gripper_width
    rng = np.random.default_rng(seed)
    lo, hi = arm.limits.lower, arm.limits.upper
    qs = rng.uniform(lo, hi, size=(samples, 6))
    ws = rng.uniform(0.0, arm.model.max_opening, size=samples)
    d = np.empty((samples, len(pairs)))
    for n in range(samples):
        arm.set_joints(qs[n])
        arm.set_gripper(ws[n])
        d[n] = [_pair_distance(arm, a, b, far) for a, b in pairs]

    def at(x, a, b):
        arm.set_joints(np.clip(x[:6], lo, hi))
        arm.set_gripper(float(np.clip(x[6], 0.0, arm.model.max_opening)))
        return _pair_distance(arm, a, b, far)

    out = {}
    for k, (a, b) in enumerate(pairs):
        contact = float(np.mean(d[:, k] < 0.0))
        least = float(d[:, k].min())
        if contact == 1.0:
            cls = "always"
        elif contact > 0.0:
            cls = "checked"
        else:
            for n in np.argsort(d[:, k])[:3]:
                r = minimize(at, np.r_[qs[n], ws[n]], args=(a, b), method="Nelder-Mead",
                             options={"xatol": 1e-4, "fatol": 1e-5, "maxfev": 600})
                least = min(least, float(r.fun))
            cls = "never" if least > 0.0 else "checked"
        out[(names[a], names[b])] = (cls, least, contact)
    arm.set_gripper(w_was)
    arm.set_joints(q_was)
    return out


def shape_points(arm, link: int) -> tuple[np.ndarray, np.ndarray]:
    """Points of a link's collision shapes in its URDF frame, each with a radius: the
    vertices of meshes and boxes (radius 0), the centres of spheres (their radius)."""
    cid, body = arm.cid, arm.body
    st = pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=cid)
    com = _matrix(st[0], st[1])  # the shapes are placed in the link's inertial frame
    frame = _matrix(st[4], st[5])
    to_frame = np.linalg.inv(frame) @ com
    pts, rad = [], []
    for shape in pb.getCollisionShapeData(body, link, physicsClientId=cid):
        kind, dims, pos, orn = shape[2], shape[3], shape[5], shape[6]
        if kind == pb.GEOM_MESH:
            v = np.array(pb.getMeshData(body, link, physicsClientId=cid)[1], float)  # (inertial frame)
            r = np.zeros(len(v))
        elif kind == pb.GEOM_BOX:
            half = np.asarray(dims, float) / 2.0
            corners = np.array(list(itertools.product(*zip(-half, half))))
            v = (_matrix(pos, orn) @ np.c_[corners, np.ones(8)].T).T[:, :3]
            r = np.zeros(8)
        elif kind == pb.GEOM_SPHERE:
            v, r = np.array([pos], float), np.array([dims[0]], float)
        else:
            raise ValueError(f"collision shape type {kind} of link {link} not bounded")
        pts.append((to_frame @ np.c_[v, np.ones(len(v))].T).T[:, :3])
        rad.append(r)
    return np.vstack(pts), np.concatenate(rad)


def _matrix(p, o) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.array(pb.getMatrixFromQuaternion(o)).reshape(3, 3)
    m[:3, 3] = p
    return m
