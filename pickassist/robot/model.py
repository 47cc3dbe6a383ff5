"""The cell's robot model: a UR5e arm with a Robotiq 2F-85 gripper, from airo-models.

The arm is the e-Series UR5 (``ur5e``) and the gripper the Robotiq 2F-85
(``robotiq_2f_85``), both as packaged by airo-models; nothing here is a hand-written
robot description.  :func:`cell_robot_urdf` joins the two URDFs into one (the gripper's
``base_link`` fixed to the arm's ``tool0`` flange frame) and adds a ``tcp`` link between
the fingertip pads, so pybullet sees one body whose end-effector link is the tool centre
point.  The paper's cell (Qian et al., Fig. 19 and 23) uses a UR5 with a two-finger
gripper; the e-Series has the same reach (850 mm) and joint speed limits.

The TCP frame has the gripper's orientation: z is the approach direction (out of the
flange) and the fingers close along its x axis.

The gripper's mimic joints are not enforced by pybullet; :meth:`RobotModel.gripper_joint_positions`
spreads one ``finger_joint`` angle to every mimic joint with the multipliers read from
the URDF's ``<mimic>`` tags.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ARM_JOINT_NAMES",
    "JointLimits",
    "RobotModel",
    "cell_robot_urdf",
    "robot_model",
]

ARM_JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
"""The UR5e's six revolute joints, base to wrist."""

GRIPPER_PREFIX = "gripper_"
"""Prefix given to every link and joint of the gripper URDF (its names clash with the arm's)."""

TCP_LINK = "tcp"
"""Name of the added tool-centre-point link."""

PAD_THICKNESS = 0.00635
"""Thickness of a Robotiq 2F-85 finger pad (m), from the pad box in the airo-models URDF."""

#: Colours used when the collision geometry stands in for the visual meshes.
_ARM_RGBA = "0.72 0.74 0.78 1"
_JOINT_RGBA = "0.22 0.22 0.24 1"
_GRIPPER_RGBA = "0.12 0.12 0.12 1"
_PAD_RGBA = "0.85 0.85 0.85 1"


def LINK_RGBA(link: str) -> list | None:  # noqa: N802 - a table, spelled as a constant
    """Display colour of a robot link (UR light grey, blue joint caps, black gripper)."""
    def rgba(s: str) -> list:
        return [float(v) for v in s.split()]

    if link.startswith(GRIPPER_PREFIX):
        return rgba(_PAD_RGBA if "pad" in link else _GRIPPER_RGBA)
    if link in ("shoulder_link", "wrist_1_link", "wrist_3_link"):
        return rgba(_JOINT_RGBA)
    if link in ("base_link_inertia", "upper_arm_link", "forearm_link", "wrist_2_link"):
        return rgba(_ARM_RGBA)
    return None


@dataclass(frozen=True)
class JointLimits:
    """Position, velocity and acceleration limits of the arm joints, read from the URDF.

    Attributes
    ----------
    names : tuple of str
        Joint names in order (:data:`ARM_JOINT_NAMES`).
    lower, upper : ndarray, shape (6,)
        Position limits (rad).
    velocity : ndarray, shape (6,)
        Speed limits (rad/s); 3.14 rad/s on every UR5e joint.
    acceleration : ndarray, shape (6,)
        Acceleration limits (rad/s^2): the URDF's ``drake:acceleration`` attribute.
    effort : ndarray, shape (6,)
        Torque limits (N m).
    """

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    effort: np.ndarray


@dataclass(frozen=True)
class RobotModel:
    """Everything about the robot description that the simulation and the checks need.

    Attributes
    ----------
    urdf_path : str
        The merged URDF (arm + gripper + tcp link).
    limits : JointLimits
        Arm joint limits from the arm URDF.
    mimic : dict of str to float
        Gripper joint name (prefixed) -> multiplier of the driving ``finger_joint`` angle.
    finger_joint : str
        The gripper's driving joint (prefixed).
    finger_range : tuple of float
        Range of the driving joint (rad): 0 is fully open.
    tcp_offset : ndarray, shape (3,)
        Position of the TCP in the gripper's base frame (m).
    width_table : tuple of ndarray
        ``(q, width)``: finger joint angle and the gap between the pads (m), from forward
        kinematics of the gripper; width decreases monotonically with q.
    """

    urdf_path: str
    limits: JointLimits
    mimic: dict
    finger_joint: str
    finger_range: tuple[float, float]
    tcp_offset: np.ndarray
    width_table: tuple[np.ndarray, np.ndarray] = field(repr=False)

    @property
    def max_opening(self) -> float:
        """Largest gap between the pads (m); about 0.085 for the 2F-85."""
        return float(self.width_table[1].max())

    def finger_angle(self, width: float) -> float:
        """Driving joint angle (rad) that opens the pads ``width`` metres apart."""
        q, w = self.width_table
        # width(q) is decreasing: interpolate on the reversed table.
        return float(np.interp(width, w[::-1], q[::-1]))

    def opening_width(self, angle: float) -> float:
        """Gap between the pads (m) at driving joint angle ``angle`` (rad)."""
        q, w = self.width_table
        return float(np.interp(angle, q, w))

    def gripper_joint_positions(self, width: float) -> dict:
        """Angle of every gripper joint (prefixed name -> rad) for an opening ``width`` (m)."""
        a = self.finger_angle(width)
        out = {self.finger_joint: a}
        for name, mult in self.mimic.items():
            out[name] = mult * a
        return out


def _read(name: str) -> tuple[dict, str]:
    from airo_models import get_urdf_path
    from airo_models import urdf as airo_urdf

    path = get_urdf_path(name)
    d = airo_urdf.read_urdf(path)
    airo_urdf.make_paths_absolute(d, path)
    return d, path


def _as_list(x) -> list:
    if x is None:
        return []
    return x if isinstance(x, list) else [x]


def _collision_as_visual(link: dict, rgba: str) -> None:
    """Replace a link's visual meshes by its (much lighter) collision geometry."""
    cols = _as_list(link.get("collision"))
    if not cols:
        link.pop("visual", None)
        return
    vis = []
    for c in cols:
        v = {k: copy.deepcopy(c[k]) for k in ("origin", "geometry") if k in c}
        v["material"] = {"@name": "", "color": {"@rgba": rgba}}
        vis.append(v)
    link["visual"] = vis if len(vis) > 1 else vis[0]


def _limits(arm: dict) -> JointLimits:
    joints = {j["@name"]: j for j in _as_list(arm["robot"]["joint"])}
    rows = []
    for n in ARM_JOINT_NAMES:
        lim = joints[n]["limit"]
        rows.append((float(lim["@lower"]), float(lim["@upper"]), float(lim["@velocity"]),
                     float(lim["@drake:acceleration"]), float(lim["@effort"])))
    a = np.array(rows)
    return JointLimits(ARM_JOINT_NAMES, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])


def _gripper_kinematics(gripper_path: str, mimic: dict, finger: str) -> tuple[np.ndarray, tuple]:
    """TCP offset and the angle -> pad-gap table, by forward kinematics of the gripper alone."""
    import pybullet as pb

    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(gripper_path, useFixedBase=True, physicsClientId=cid)
        idx = {pb.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j
               for j in range(pb.getNumJoints(body, physicsClientId=cid))}
        pads = [idx["left_inner_finger_pad_joint"], idx["right_inner_finger_pad_joint"]]
        lo, hi = 0.0, float(pb.getJointInfo(body, idx[finger], physicsClientId=cid)[9])
        qs = np.linspace(lo, hi, 41)
        widths, mids = [], []
        for q in qs:
            pb.resetJointState(body, idx[finger], q, physicsClientId=cid)
            for name, m in mimic.items():
                pb.resetJointState(body, idx[name], m * q, physicsClientId=cid)
            pl, pr = (np.array(pb.getLinkState(body, k, physicsClientId=cid)[4]) for k in pads)
            # gap between the pad faces = distance of the pad centres minus one pad thickness
            widths.append(max(np.linalg.norm(pl - pr) - PAD_THICKNESS, 0.0))
            mids.append((pl + pr) / 2.0)
        widths = np.array(widths)
        mids = np.array(mids)
        # TCP: midpoint of the pads at half stroke (the pads' centre line moves ~1.4 cm in z
        # over the whole stroke; half stroke is where a 2-5 cm tool handle is held).
        half = np.argmin(np.abs(widths - widths.max() / 2.0))
        tcp = mids[half].copy()
        tcp[:2] = 0.0
        return tcp, (qs, widths)
    finally:
        pb.disconnect(cid)


def _cached_urdf(text: str, stem: str) -> str:
    """Path of ``text`` written once to the URDF cache (:func:`pickassist.paths.cache_dir`),
    under ``stem`` and its digest; a file there that is not ``text`` is written again."""
    from pickassist.paths import cache_dir, write_atomic

    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = cache_dir() / f"{stem}_{digest}.urdf"
    try:
        same = path.read_text() == text
    except (OSError, UnicodeDecodeError):
        same = False
    if not same:
        write_atomic(path, text)
    return str(path)


def _give_inertia(links: list[dict]) -> None:
    """A negligible inertia for each link without one.

    pybullet prints three lines to the process's stdout for each link it loads without
    one (the Robotiq's ``base_link`` and pads: nine lines in each service's log at
    start).  Kinematics and meshes are unaffected, and these models are never simulated
    dynamically (the grasp lift test, :mod:`pickassist.perception.lift`, loads the
    gripper's own URDF).
    """
    for link in links:
        link.setdefault("inertial", {"mass": {"@value": "0.001"},
                                     "inertia": {"@ixx": "1e-7", "@ixy": "0", "@ixz": "0",
                                                 "@iyy": "1e-7", "@iyz": "0", "@izz": "1e-7"}})


def gripper_urdf_path() -> str:
    """Path of the Robotiq 2F-85 alone (airo-models' URDF, links given an inertia where
    they have none: :func:`_give_inertia`), for its kinematics and meshes."""
    from airo_models import urdf as airo_urdf

    grip, _ = _read("robotiq_2f_85")
    _give_inertia(_as_list(grip["robot"]["link"]))
    return _cached_urdf(airo_urdf.dict_to_xml_str(grip), "robotiq_2f85")


_MODELS: dict[str, RobotModel] = {}


def robot_model(visuals: str = "collision") -> RobotModel:
    """The merged arm + gripper model (built once per process and visual style).

    Parameters
    ----------
    visuals : {"collision", "mesh"}
        ``"mesh"`` keeps airo-models' detailed visual meshes (about 12 MB of OBJ, slow to
        load and to software-render); ``"collision"`` draws the collision geometry in flat
        UR colours, which is what the simulated cameras use.
    """
    if visuals not in ("collision", "mesh"):
        raise ValueError(f"visuals must be 'collision' or 'mesh', got {visuals!r}")
    if visuals in _MODELS:
        return _MODELS[visuals]
    arm, _ = _read("ur5e")
    grip, _ = _read("robotiq_2f_85")
    limits = _limits(arm)

    g = grip["robot"]
    mimic_raw = {j["@name"]: float(j["mimic"]["@multiplier"])
                 for j in _as_list(g["joint"]) if "mimic" in j}
    drivers = {j["mimic"]["@joint"] for j in _as_list(g["joint"]) if "mimic" in j}
    (finger,) = drivers
    tcp, table = _gripper_kinematics(gripper_urdf_path(), mimic_raw, finger)

    # Rename gripper links/joints (base_link and base_link_inertia clash with the arm's).
    for link in _as_list(g["link"]):
        link["@name"] = GRIPPER_PREFIX + link["@name"]
    for j in _as_list(g["joint"]):
        j["@name"] = GRIPPER_PREFIX + j["@name"]
        j["parent"]["@link"] = GRIPPER_PREFIX + j["parent"]["@link"]
        j["child"]["@link"] = GRIPPER_PREFIX + j["child"]["@link"]
        if "mimic" in j:
            j["mimic"]["@joint"] = GRIPPER_PREFIX + j["mimic"]["@joint"]

    a = arm["robot"]
    if visuals == "collision":
        for link in _as_list(a["link"]):
            rgba = _JOINT_RGBA if link["@name"] in ("shoulder_link", "wrist_1_link",
                                                     "wrist_3_link") else _ARM_RGBA
            _collision_as_visual(link, rgba)
        for link in _as_list(g["link"]):
            _collision_as_visual(link, _PAD_RGBA if "pad" in link["@name"] else _GRIPPER_RGBA)

    links = _as_list(a["link"]) + _as_list(g["link"]) + [{"@name": TCP_LINK}]
    _give_inertia(links)
    joints = _as_list(a["joint"]) + _as_list(g["joint"]) + [
        {"@name": "tool0-gripper", "@type": "fixed",
         "origin": {"@xyz": "0 0 0", "@rpy": "0 0 0"},
         "parent": {"@link": "tool0"}, "child": {"@link": GRIPPER_PREFIX + "base_link"}},
        {"@name": "gripper-tcp", "@type": "fixed",
         "origin": {"@xyz": " ".join(f"{v:.6f}" for v in tcp), "@rpy": "0 0 0"},
         "parent": {"@link": GRIPPER_PREFIX + "base_link"}, "child": {"@link": TCP_LINK}},
    ]
    merged = {"robot": {"@name": "ur5e_robotiq_2f_85", "@xmlns:drake": "http://drake.mit.edu",
                        "link": links, "joint": joints}}
    from airo_models import urdf as airo_urdf

    path = _cached_urdf(airo_urdf.dict_to_xml_str(merged), f"ur5e_2f85_{visuals}")
    model = RobotModel(
        urdf_path=path,
        limits=limits,
        mimic={GRIPPER_PREFIX + k: v for k, v in mimic_raw.items()},
        finger_joint=GRIPPER_PREFIX + finger,
        finger_range=(float(table[0][0]), float(table[0][-1])),
        tcp_offset=tcp,
        width_table=table,
    )
    _MODELS[visuals] = model
    return model


def cell_robot_urdf(visuals: str = "collision") -> str:
    """Path of the merged UR5e + Robotiq 2F-85 URDF (see :func:`robot_model`)."""
    return robot_model(visuals).urdf_path


if __name__ == "__main__":  # pragma: no cover - inspection aid
    m = robot_model()
    print(json.dumps({"urdf": m.urdf_path, "tcp_offset": m.tcp_offset.tolist(),
                      "max_opening": m.max_opening}, indent=1))
