"""The simulated cell: a pybullet DIRECT scene of the paper's cell (Qian et al., Fig. 19, 23).

What is in it (positions from :mod:`pickassist.geometry`, names from
:mod:`pickassist.executor_core.tasks`):

* the floor and the table;
* the UR5e + Robotiq 2F-85 on its base (:mod:`pickassist.robot`), posed from ``robot/state``;
* the obstacle box of the scenario's width and height (:func:`~pickassist.geometry.obstacle_box`);
* ``screwdriver`` (handle + shaft) lying across two small stands at its tool place, its
  axis along x so that a top-down grasp (:func:`~pickassist.robot.arm.down_quat`, the
  fingers closing along world y) closes across the handle;
* ``screw_box``, a 12 x 6 x 6 cm box of screws at its place (6 cm across the fingers);
* the ``cloth``: two corner handles (``cloth`` is the robot's, ``cloth_person`` the
  person's) joined by a simple kinematic cloth - rows of thin panels that hang from the
  held edge and trail behind it, resting on whatever is under them (table or box top);
* tool places: flat grey pads where tools lie and where the screwdriver is put back;
* the person's hand: a glove-coloured palm and fingers, moved along a demonstration
  trajectory at its recorded timing.

Everything is kinematic (poses are set, nothing is simulated dynamically): the robot
follows the executor's joint state, a grasped object follows the gripper, a handed-over
object follows the hand, a released object rests where it was let go.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb

from pickassist.geometry import CELL, Box, obstacle_box
from pickassist.robot.arm import UR5eArm, box_body

__all__ = ["GLOVE_BOXES", "GLOVE_RGBA", "HAND_PALM_SIZE", "HAND_YAW", "HELD_SCREWDRIVER", "WorldScene",
           "has_gpu_render_node", "select_renderer"]


def has_gpu_render_node(dri: Path = Path("/dev/dri")) -> bool:
    """Whether the machine has a GPU render node (``renderD*`` under ``dri``)."""
    return any(dri.glob("renderD*"))


def select_renderer(client: int, which: str = "auto") -> int:
    """The pybullet renderer for the cameras of ``client``.

    ``"egl"`` loads pybullet's EGL plugin (OpenGL without a display; on a machine without
    a GPU Mesa's llvmpipe rasterises on all cores) and uses ``ER_BULLET_HARDWARE_OPENGL``;
    ``"tiny"`` is pybullet's single-threaded TinyRenderer; ``"auto"`` tries EGL where the
    machine has a GPU (a DRM render node, ``/dev/dri/renderD*``), falling back to
    TinyRenderer, and uses TinyRenderer where it has none.

    Why not EGL without a GPU: there llvmpipe runs pybullet's OpenGL renderer on the CPU
    with a fixed cost of ~35 ms of one core per image, the same at 80 x 60 as at
    320 x 240.  ``perf`` puts a third of it in one Mesa loop storing 16-bit values, which
    fits the 4096 x 4096 16-bit shadow map that pybullet's ``GLInstancingRenderer`` draws
    for every image (``useShadowMap = true`` in its source; ``shadow=0`` and
    ``COV_ENABLE_SHADOWS`` do not turn it off).  Measured on 2 cores without a GPU
    (``benchmarks/bench_world_render.py``, CPU per 320 x 240 hand frame rendered and
    encoded, three runs): EGL 54-90 ms (its rasteriser threads included), TinyRenderer
    37-39 ms.  The perception tests render with TinyRenderer too.
    """
    if which not in ("auto", "egl", "tiny"):
        raise ValueError(f"renderer must be auto, egl or tiny, got {which!r}")
    if which == "auto" and not has_gpu_render_node():
        return pb.ER_TINY_RENDERER
    if which in ("auto", "egl"):
        try:
            import pkgutil

            loader = pkgutil.get_loader("eglRenderer")
            plugin = -1 if loader is None else pb.loadPlugin(loader.get_filename(), "_eglRendererPlugin",
                                                               physicsClientId=client)
        except Exception:  # noqa: BLE001 - no EGL here: fall back
            plugin = -1
        if plugin >= 0:
            return pb.ER_BULLET_HARDWARE_OPENGL
        if which == "egl":
            raise RuntimeError("pybullet's EGL renderer plugin could not be loaded")
    return pb.ER_TINY_RENDERER

GLOVE_RGBA = (0.12, 0.35, 0.90, 1.0)
"""The person's glove: saturated blue (no other object in the cell has this hue)."""
HAND_PALM_SIZE = (0.09, 0.085, 0.03)
"""Palm box (length along the fingers, width, thickness), m; the hand position is its centre."""
GLOVE_BOXES = (
    ("palm", (HAND_PALM_SIZE[0] / 2, HAND_PALM_SIZE[1] / 2, HAND_PALM_SIZE[2] / 2), (0.0, 0.0, 0.0), 0.0),
    ("fingers", (0.04, HAND_PALM_SIZE[1] / 2 - 0.004, 0.011), (HAND_PALM_SIZE[0] / 2 + 0.04, 0.0, -0.004), 0.0),
    ("thumb", (0.03, 0.011, 0.011), (0.01, HAND_PALM_SIZE[1] / 2 + 0.01, -0.004), 0.6),
)
"""The glove's parts: (name, half extents, centre in the hand's frame, yaw about its z), m
and rad.  The world draws them (they have no collision: the person is not simulated);
:mod:`pickassist.evaluation.glove` measures the robot against them."""
HAND_YAW = np.pi
"""The hand's turn about the vertical: the fingers point towards -x, the palm lies flat."""
HELD_SCREWDRIVER = ((0.0, -0.11, -0.02), (-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)))
"""How the person holds the screwdriver out to be fetched: its pose (the handle's centre,
the handle -> shaft axis its local z) in the hand's frame.  The fist closes on the shaft
under the palm, across it (along the hand's y), and the handle sticks out on the little
finger's side, the side away from the thumb, as a tool is offered handle first: its near
end 1.75 cm beyond the palm's edge, its centre 11 cm from the palm's.  (Held by the handle
along the fingers, the handle lay under the palm and a grasp of it closed on the hand.)"""
TABLE_RGBA = (0.45, 0.33, 0.22, 1.0)
OBSTACLE_RGBA = (0.78, 0.62, 0.42, 1.0)
CLOTH_RGBA = (0.92, 0.82, 0.30, 1.0)
PLACE_RGBA = (0.30, 0.30, 0.32, 1.0)

SCREWDRIVER_HANDLE = (0.016, 0.10)  # radius, length
SCREWDRIVER_SHAFT = (0.0035, 0.10)
SCREWDRIVER_GRASP_HEIGHT = 0.055
"""Height of the handle's axis above the table on its stands (the grasp height)."""
SCREW_BOX_SIZE = (0.12, 0.06, 0.06)
CLOTH_HANDLE = (0.012, 0.07)  # radius, height
CLOTH_LENGTH = 0.60
"""Extent of the cloth behind its held edge (m), enough to cover the widest box."""
CLOTH_ROWS = 6


def _quat_axis_x() -> list:
    """Orientation turning a body's local z axis onto world +x (the screwdriver lies along x)."""
    return list(pb.getQuaternionFromEuler((0.0, np.pi / 2.0, 0.0)))


@dataclass
class _Attachment:
    parent: str          # "gripper", "hand" or "world"
    rel_pos: np.ndarray  # pose in the parent's frame (world pose when parent is "world")
    rel_orn: np.ndarray


class WorldScene:
    """The cell in one pybullet DIRECT client.

    Parameters
    ----------
    obstacle_size : (width, height)
        The obstacle box (the paper's Table 1 values or any other positive size).
    hand_start : array_like (3,), optional
        Where the hand is before its motion (defaults to the hand's rest place).
    """

    def __init__(self, obstacle_size=(0.14, 0.185), hand_start=None, cell=CELL, renderer: str = "auto"):
        self.cell = cell
        self.cid = pb.connect(pb.DIRECT)
        self.renderer = select_renderer(self.cid, renderer)
        top = cell.table_top_z
        self.top = top
        self.bodies: dict[str, int] = {}
        # floor (2 x 2 m: larger triangles cost the software renderer dearly) and table
        self.bodies["floor"] = box_body(self.cid, Box(np.array([0.1, 0.0, -0.005]), np.array([2.0, 2.0, 0.01])),
                                        (0.55, 0.55, 0.55, 1.0), collision=False)
        self.table = Box(np.array([0.0, 0.0, top / 2.0]), np.array(cell.table_size[:2] + (top,)))
        self.bodies["table"] = box_body(self.cid, self.table, TABLE_RGBA, collision=False)
        # robot
        self.arm = UR5eArm(client=self.cid, cell=cell)
        # obstacle
        self.obstacle = obstacle_box(*obstacle_size, cell=cell)
        self.bodies["obstacle"] = box_body(self.cid, self.obstacle, OBSTACLE_RGBA, collision=False)
        # tool places
        for name, xy in (("place_screwdriver", cell.screwdriver_xy), ("place_screw_box", cell.screw_box_xy),
                         ("place_return", cell.tool_return_xy)):
            self.bodies[name] = box_body(self.cid, Box(np.array([xy[0], xy[1], top + 0.002]),
                                                       np.array([0.26, 0.12, 0.004])), PLACE_RGBA, collision=False)
        for name, xy in (("stands_screwdriver", cell.screwdriver_xy), ("stands_return", cell.tool_return_xy)):
            # posts under the handle's end and under the shaft, clear of the fingers
            for k, dx in enumerate((-0.07, 0.11)):
                h = SCREWDRIVER_GRASP_HEIGHT - (SCREWDRIVER_HANDLE[0] if dx < 0 else SCREWDRIVER_SHAFT[0])
                self.bodies[f"{name}_{k}"] = box_body(
                    self.cid, Box(np.array([xy[0] + dx, xy[1], top + h / 2.0]), np.array([0.012, 0.03, h])),
                    PLACE_RGBA, collision=False)
        # objects
        self.objects: dict[str, int] = {}
        self.attach: dict[str, _Attachment] = {}
        self.objects["screwdriver"] = self._screwdriver()
        self.rest_pose: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._place("screwdriver", cell.on_table(cell.screwdriver_xy, SCREWDRIVER_GRASP_HEIGHT), _quat_axis_x())
        sb = np.array(SCREW_BOX_SIZE)
        self.objects["screw_box"] = self._box_object(sb, (0.20, 0.60, 0.25, 1.0))
        self._place("screw_box", cell.on_table(cell.screw_box_xy, sb[2] / 2.0), [0, 0, 0, 1])
        off = np.asarray(cell.covering_robot_offset)
        r, h = CLOTH_HANDLE
        for name, xy in (("cloth", cell.covering_start[:2] + off[:2]), ("cloth_person", cell.covering_start[:2])):
            vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=r, length=h, rgbaColor=(0.85, 0.35, 0.10, 1.0),
                                       physicsClientId=self.cid)
            self.objects[name] = pb.createMultiBody(0.0, -1, vis, [0, 0, 0], physicsClientId=self.cid)
            self._place(name, cell.on_table(tuple(xy), h / 2.0), [0, 0, 0, 1])
        # the cloth's rows: created once, laid out by update_cloth()
        lx = abs(cell.covering_robot_offset[0]) + 0.04
        self.cloth_rows: list[int] = []
        for _ in range(CLOTH_ROWS):
            shape = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[lx / 2, CLOTH_LENGTH / CLOTH_ROWS / 2, 0.002],
                                         rgbaColor=CLOTH_RGBA, physicsClientId=self.cid)
            self.cloth_rows.append(pb.createMultiBody(0.0, -1, shape, [0, 0, 0], physicsClientId=self.cid))
        self._cloth_span: tuple | None = None
        # hand
        self.hand_body = self._hand()
        self.hand_position = np.asarray(hand_start if hand_start is not None
                                        else cell.on_table(cell.hand_rest_xy, 0.03), float)
        self.hand_orientation = np.array(pb.getQuaternionFromEuler((0.0, 0.0, HAND_YAW)))  # fingers towards -x
        self.set_hand(self.hand_position)
        self.update_cloth()

    # ---------------------------------------------------------------- building
    def _screwdriver(self) -> int:
        hr, hl = SCREWDRIVER_HANDLE
        sr, sl = SCREWDRIVER_SHAFT
        c = self.cid
        hv = pb.createVisualShape(pb.GEOM_CYLINDER, radius=hr, length=hl, rgbaColor=(0.85, 0.10, 0.10, 1.0),
                                  physicsClientId=c)
        sv = pb.createVisualShape(pb.GEOM_CYLINDER, radius=sr, length=sl, rgbaColor=(0.75, 0.75, 0.78, 1.0),
                                  physicsClientId=c)
        # base = handle (its centre is the object's pose), link = shaft along the handle's +z
        return pb.createMultiBody(0.0, -1, hv, [0, 0, 0], linkMasses=[0.0], linkCollisionShapeIndices=[-1],
                                  linkVisualShapeIndices=[sv], linkPositions=[[0, 0, (hl + sl) / 2.0]],
                                  linkOrientations=[[0, 0, 0, 1]], linkInertialFramePositions=[[0, 0, 0]],
                                  linkInertialFrameOrientations=[[0, 0, 0, 1]], linkParentIndices=[0],
                                  linkJointTypes=[pb.JOINT_FIXED], linkJointAxis=[[0, 0, 1]], physicsClientId=c)

    def _box_object(self, size, rgba) -> int:
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=(np.asarray(size) / 2.0).tolist(), rgbaColor=rgba,
                                   physicsClientId=self.cid)
        return pb.createMultiBody(0.0, -1, vis, [0, 0, 0], physicsClientId=self.cid)

    def _hand(self) -> int:
        c = self.cid
        (_, palm_half, _, _), *links = GLOVE_BOXES
        palm = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(palm_half), rgbaColor=GLOVE_RGBA,
                                    physicsClientId=c)
        shapes = [pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half), rgbaColor=GLOVE_RGBA,
                                       physicsClientId=c) for _, half, _, _ in links]
        return pb.createMultiBody(
            0.0, -1, palm, [0, 0, 0], linkMasses=[0.0] * len(links), linkCollisionShapeIndices=[-1] * len(links),
            linkVisualShapeIndices=shapes, linkPositions=[list(at) for _, _, at, _ in links],
            linkOrientations=[list(pb.getQuaternionFromEuler((0, 0, yaw))) for _, _, _, yaw in links],
            linkInertialFramePositions=[[0, 0, 0]] * len(links),
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * len(links), linkParentIndices=[0] * len(links),
            linkJointTypes=[pb.JOINT_FIXED] * len(links), linkJointAxis=[[0, 0, 1]] * len(links),
            physicsClientId=c)

    def _place(self, name: str, pos, orn) -> None:
        pos, orn = np.asarray(pos, float), np.asarray(orn, float)
        self.attach[name] = _Attachment("world", pos, orn)
        self.rest_pose.setdefault(name, (pos.copy(), orn.copy()))
        pb.resetBasePositionAndOrientation(self.objects[name], pos.tolist(), orn.tolist(), physicsClientId=self.cid)

    # ------------------------------------------------------------------ poses
    def close(self) -> None:
        if self.cid is not None:
            pb.disconnect(self.cid)
            self.cid = None

    def parent_pose(self, parent: str) -> tuple[np.ndarray, np.ndarray]:
        if parent == "gripper":
            return self.arm.link_pose("tcp")
        if parent == "hand":
            return self.hand_position, self.hand_orientation
        return np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        p, o = pb.getBasePositionAndOrientation(self.objects[name], physicsClientId=self.cid)
        return np.array(p), np.array(o)

    def attach_to(self, name: str, parent: str) -> None:
        """Fix ``name`` to ``parent`` ("gripper", "hand") where it is now (relative pose kept)."""
        p, o = self.object_pose(name)
        pp, po = self.parent_pose(parent)
        ip, io = pb.invertTransform(pp.tolist(), po.tolist())
        rp, ro = pb.multiplyTransforms(ip, io, p.tolist(), o.tolist())
        self.attach[name] = _Attachment(parent, np.array(rp), np.array(ro))

    def release(self, name: str) -> None:
        """Let go of ``name``: it rests below where it is (on the table, a stand or the box)."""
        p, o = self.object_pose(name)
        rest_p, rest_o = self.rest_pose[name]
        z_rest = rest_p[2] - self.top  # its resting height above a surface
        surface = self.top
        if self.obstacle.contains_xy(p[None])[0]:
            surface = self.obstacle.top_z
        if name == "screwdriver":
            # on a pair of stands (its place or the return place) it lies at the grasp height,
            # flat on the table at its handle radius
            on_stands = any(np.hypot(p[0] - xy[0], p[1] - xy[1]) < 0.05
                            for xy in (self.cell.screwdriver_xy, self.cell.tool_return_xy))
            z_rest = SCREWDRIVER_GRASP_HEIGHT if on_stands else SCREWDRIVER_HANDLE[0]
            o = np.asarray(_quat_axis_x())
        else:
            o = rest_o
        self.attach[name] = _Attachment("world", np.array([p[0], p[1], surface + z_rest]), np.asarray(o))
        self._apply(name)

    def _apply(self, name: str) -> None:
        a = self.attach[name]
        if a.parent == "world":
            p, o = a.rel_pos, a.rel_orn
        else:
            pp, po = self.parent_pose(a.parent)
            p, o = pb.multiplyTransforms(pp.tolist(), po.tolist(), a.rel_pos.tolist(), a.rel_orn.tolist())
        pb.resetBasePositionAndOrientation(self.objects[name], list(p), list(o), physicsClientId=self.cid)

    def set_robot(self, q, gripper_width: float) -> None:
        """Pose the robot (joints in rad, gripper opening in m) and what it carries."""
        self.arm.set_joints(q)
        self.arm.set_gripper(gripper_width)
        for name, a in self.attach.items():
            if a.parent == "gripper":
                self._apply(name)

    def set_hand(self, position, orientation=None) -> None:
        """Move the glove (palm centre) and what it holds."""
        self.hand_position = np.asarray(position, float)
        if orientation is not None:
            self.hand_orientation = np.asarray(orientation, float)
        pb.resetBasePositionAndOrientation(self.hand_body, self.hand_position.tolist(),
                                           self.hand_orientation.tolist(), physicsClientId=self.cid)
        for name, a in self.attach.items():
            if a.parent == "hand":
                self._apply(name)

    # ------------------------------------------------------------------ cloth
    def surface_z(self, x0: float, x1: float, y: float) -> float:
        """Top of whatever is under the strip x in [x0, x1] at y: the box top or the table."""
        b = self.obstacle
        bx0, bx1 = b.center[0] - b.size[0] / 2, b.center[0] + b.size[0] / 2
        by0, by1 = b.center[1] - b.size[1] / 2, b.center[1] + b.size[1] / 2
        if x1 > bx0 and x0 < bx1 and by0 <= y <= by1:
            return b.top_z
        return self.top

    def update_cloth(self) -> None:
        """Lay the cloth rows behind the edge held by the two handles.

        Row k (k = 0 nearest the edge) lies a distance d_k = (k + 1/2) L / K behind the
        edge, along -y (the sweep runs along +y).  It hangs from the edge at a 45 degree
        slope, z_k = max(z_edge - d_k, surface(y_k) + 3 mm): so it rests on the table or the
        box top wherever it reaches them - a cloth drawn over the box covers it.
        """
        pr, _ = self.object_pose("cloth")
        ph, _ = self.object_pose("cloth_person")
        top_r = pr[2] + CLOTH_HANDLE[1] / 2.0
        top_h = ph[2] + CLOTH_HANDLE[1] / 2.0 if self.attach["cloth_person"].parent == "world" else ph[2]
        x0, x1 = sorted((pr[0], ph[0]))
        span = (round(x0, 4), round(x1, 4), round(pr[1], 4), round(ph[1], 4), round(top_r, 4), round(top_h, 4))
        if span == self._cloth_span:
            return
        self._cloth_span = span
        y_edge = (pr[1] + ph[1]) / 2.0
        z_edge = min(top_r, top_h)
        dy = CLOTH_LENGTH / CLOTH_ROWS
        ymin = -self.cell.table_size[1] / 2.0 + dy / 2.0
        self.cloth_layout = []
        for k, body in enumerate(self.cloth_rows):
            d = (k + 0.5) * dy
            y = max(y_edge - d, ymin)
            z = max(z_edge - d, self.surface_z(x0, x1, y) + 0.003)
            self.cloth_layout.append(((x0 + x1) / 2.0, y, z))
            pb.resetBasePositionAndOrientation(body, [(x0 + x1) / 2.0, y, z], [0, 0, 0, 1],
                                               physicsClientId=self.cid)

    # ------------------------------------------------------------------ update
    def update_attachments(self) -> None:
        for name in self.attach:
            self._apply(name)
        self.update_cloth()

    def snapshot(self) -> dict:
        """Every pose that changes while the world runs (for a render worker's copy)."""
        return {
            "q": self.arm.q.tolist(),
            "width": float(self.arm.gripper_width),
            "hand": (self.hand_position.tolist(), self.hand_orientation.tolist()),
            "objects": {n: tuple(v.tolist() for v in self.object_pose(n)) for n in self.objects},
            "cloth": [list(pb.getBasePositionAndOrientation(b, physicsClientId=self.cid)[0])
                      for b in self.cloth_rows],
        }

    def apply_snapshot(self, snap: dict) -> None:
        """Pose everything as in ``snap`` (see :meth:`snapshot`); attachments are not used."""
        c = self.cid
        self.arm.set_joints(snap["q"])
        self.arm.set_gripper(snap["width"])
        self.hand_position, self.hand_orientation = (np.asarray(v, float) for v in snap["hand"])
        pb.resetBasePositionAndOrientation(self.hand_body, snap["hand"][0], snap["hand"][1], physicsClientId=c)
        for n, (p, o) in snap["objects"].items():
            pb.resetBasePositionAndOrientation(self.objects[n], p, o, physicsClientId=c)
        for b, p in zip(self.cloth_rows, snap["cloth"]):
            pb.resetBasePositionAndOrientation(b, p, [0, 0, 0, 1], physicsClientId=c)

    def truth_objects(self) -> dict:
        """Object name -> pose dict (sim/truth ``objects``)."""
        out = {}
        for name in self.objects:
            p, o = self.object_pose(name)
            out[name] = {"position": [float(v) for v in p], "orientation": [float(v) for v in o]}
        return out
