"""The world's core: scene + scenario playback + cameras, stepped by time (no Zenoh).

``WorldSim`` is what ``services/world`` runs.  Each :meth:`WorldSim.step` plays the
person's hand at its recorded timing (the scenario's demonstration, starting
``start_delay_s`` after the world's start), applies the latest ``robot/state`` (joints,
gripper opening, held object), and moves attached objects:

* the robot reports ``held_object = X`` and X is within 6 cm of the TCP: X is fixed to
  the gripper (it was grasped);
* X was in the gripper and the robot no longer holds it: if the hand is within 8 cm,
  X is fixed to the hand (handed over), otherwise it rests below where it was released.

:meth:`WorldSim.render` produces the two RGB-D frames, :meth:`WorldSim.truth` the
``sim/truth`` message (hand position, object poses, obstacle size, and ``phase``: the
fraction of the person's motion done, which reaches 1.0 when the motion ends).
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from pickassist.bus.keys import key_for
from pickassist.world_core.camera import Camera
from pickassist.world_core.scenario import Scenario
from pickassist.world_core.scene import HELD_SCREWDRIVER, WorldScene

__all__ = ["WorldSim", "default_cameras"]

GRASP_ATTACH_DISTANCE = 0.06
HANDOVER_ATTACH_DISTANCE = 0.08


def default_cameras(cell=None) -> dict[str, Camera]:
    """The two cameras: ``hand`` on the person's workspace, ``scene`` over the table."""
    from pickassist.geometry import CELL

    c = cell or CELL
    top = c.table_top_z
    return {
        "hand": Camera.looking_at("hand", [1.15, -0.55, top + 0.75], [0.30, 0.0, top + 0.12]),
        "scene": Camera.looking_at("scene", [0.65, 0.0, top + 1.05], [-0.05, 0.0, top]),
    }


class WorldSim:
    """The simulated cell for one scenario.

    Parameters
    ----------
    scenario : Scenario
    start_ns : int
        World time at which the scenario starts (the hand moves at start + delay).
    cameras : dict of str to Camera, optional
    renderer : {"auto", "egl", "tiny"}
        See :func:`~pickassist.world_core.scene.select_renderer`.
    """

    def __init__(self, scenario: Scenario, start_ns: int, cameras: dict | None = None,
                 renderer: str = "auto"):
        self.scenario = scenario
        self.start_ns = int(start_ns)
        hand0 = scenario.hand.positions[0]
        self.scene = WorldScene(scenario.obstacle, hand_start=hand0, renderer=renderer)
        self.cameras = cameras or default_cameras()
        self.motion_start_ns = self.start_ns + int(round(scenario.start_delay_s * 1e9))
        self.motion_end_ns = self.motion_start_ns + int(round(scenario.hand.duration * 1e9))
        self.held_by_robot: str | None = None
        self._robot_state: dict | None = None
        self._rendered_state: dict | None = None  # the robot/state the last step applied
        self.events: list[tuple[int, str, str]] = []
        s = self.scene
        if scenario.task == "OHTR_screwdriver":
            # the person holds the screwdriver out, handle first: it starts in the hand
            s.set_hand(hand0)
            p, o = pb.multiplyTransforms(s.hand_position.tolist(), s.hand_orientation.tolist(),
                                         *HELD_SCREWDRIVER)
            s._place("screwdriver", p, o)
            s.attach_to("screwdriver", "hand")
        if scenario.task == "OCWC":
            # the person holds their edge of the cloth
            s._place("cloth_person", hand0, [0, 0, 0, 1])
            s.attach_to("cloth_person", "hand")
        s.update_attachments()
        self.now_ns = self.start_ns

    def close(self) -> None:
        self.scene.close()

    # ------------------------------------------------------------------ inputs
    def on_robot_state(self, msg: dict) -> None:
        """robot/state: the executor's joints, gripper width and held object."""
        self._robot_state = msg

    # -------------------------------------------------------------------- step
    def hand_at(self, now_ns: int) -> np.ndarray:
        t = (int(now_ns) - self.motion_start_ns) * 1e-9
        return self.scenario.hand.at(max(0.0, t))

    def phase(self, now_ns: int) -> float:
        d = max(self.motion_end_ns - self.motion_start_ns, 1)
        return float(np.clip((int(now_ns) - self.motion_start_ns) / d, 0.0, 1.0))

    def step(self, now_ns: int) -> None:
        """Advance the world to ``now_ns``: hand, robot, attachments, cloth."""
        self.now_ns = int(now_ns)
        s = self.scene
        s.set_hand(self.hand_at(now_ns))
        rs = self._robot_state
        self._rendered_state = rs
        if rs is not None:
            s.set_robot(rs["joints"]["positions"][:6], rs["gripper"]["width"])
            held = rs.get("held_object")
            tcp, _ = s.arm.link_pose("tcp")
            if held is not None and held in s.objects and self.held_by_robot != held:
                p, _ = s.object_pose(held)
                if np.linalg.norm(p - tcp) < GRASP_ATTACH_DISTANCE:
                    s.attach_to(held, "gripper")
                    self.held_by_robot = held
                    self.events.append((self.now_ns, "grasped", held))
            if self.held_by_robot is not None and held != self.held_by_robot:
                name = self.held_by_robot
                p, _ = s.object_pose(name)
                if np.linalg.norm(p - s.hand_position) < HANDOVER_ATTACH_DISTANCE:
                    s.attach_to(name, "hand")
                    self.events.append((self.now_ns, "handed_over", name))
                else:
                    s.release(name)
                    self.events.append((self.now_ns, "released", name))
                self.held_by_robot = None
        s.update_attachments()

    # ------------------------------------------------------------------ output
    def render(self, name: str, segmentation: bool = False) -> dict:
        """RGB (H, W, 3) uint8 and depth (H, W) float32 m of one camera at the current state."""
        return self.cameras[name].render(self.scene.cid, segmentation=segmentation,
                                         renderer=self.scene.renderer)

    def camera_message(self, name: str, frame: dict, stamp_ns: int, jpeg_quality: int = 85) -> dict:
        """A ``camera_frame`` message (JPEG colour, 16-bit PNG depth in mm)."""
        from pickassist.bus.images import depth_to_mm, encode_jpeg, encode_png16

        return self.encoded_camera_message(name, encode_jpeg(frame["rgb"], quality=jpeg_quality),
                                           encode_png16(depth_to_mm(frame["depth"])), stamp_ns)

    def rendered_inputs(self) -> list:
        """``inputs`` of a frame rendered now: the robot/state the last step applied.

        The newest state applied, not the one nearest the stamp: the obstacle's self filter
        must remove the arm as it was rendered.
        """
        rs = self._rendered_state
        return [{"key": key_for("robot_state"), "seq": int(rs["seq"])}] if rs is not None and "seq" in rs else []

    def encoded_camera_message(self, name: str, jpeg: bytes, png16: bytes, stamp_ns: int,
                               inputs: list | None = None) -> dict:
        """A ``camera_frame`` message from already encoded images (see :mod:`.render_pool`).

        ``inputs``: :meth:`rendered_inputs` taken when the frame's scene state was
        (default: now, for a frame rendered since the last step).
        """
        cam = self.cameras[name]
        k = cam.intrinsics
        inputs = self.rendered_inputs() if inputs is None else inputs
        return {
            "schema_version": 1,
            "stamp_ns": int(stamp_ns),
            "camera": name,
            "color": {"encoding": "jpeg", "width": k.width, "height": k.height, "data": jpeg},
            "depth": {"encoding": "png16", "width": k.width, "height": k.height, "data": png16},
            "depth_unit_m": 0.001,
            "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
            "pose": {"position": [float(v) for v in cam.position],
                     "orientation": [float(v) for v in cam.pose_quaternion]},
            **({"inputs": inputs} if inputs else {}),
        }

    def truth(self, now_ns: int | None = None) -> dict:
        """The ``sim/truth`` message (without ``seq``)."""
        now = self.now_ns if now_ns is None else int(now_ns)
        b = self.scene.obstacle
        return {
            "schema_version": 1,
            "stamp_ns": now,
            "task": self.scenario.task,
            "phase": self.phase(now),
            "motion_start_ns": int(self.motion_start_ns),
            "motion_end_ns": int(self.motion_end_ns),
            "hand": [float(v) for v in self.scene.hand_position],
            "obstacle": {"center": [float(v) for v in b.center], "size": [float(v) for v in b.size]},
            "objects": self.scene.truth_objects(),
            "held_by_robot": self.held_by_robot,
            "seed": int(self.scenario.seed),
        }
