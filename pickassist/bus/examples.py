"""One valid example message per message type.

For tests, benchmarks and documentation: ``example("hand_observation")`` returns a fresh
dict that passes its schema.  Camera frames carry small real JPEG / PNG16 images when
OpenCV is available (``images=True``), otherwise a few placeholder bytes (still valid
against the schema, which does not decode images).
"""

from __future__ import annotations

import numpy as np

from pickassist.bus.arrays import pack_array
from pickassist.bus.keys import key_for

_POSE = {"position": [0.5, 0.0, 0.4], "orientation": [0.0, 0.0, 0.0, 1.0]}


def example(msg_type: str, seq: int = 0, stamp_ns: int = 1_700_000_000_000_000_000,
            images: bool = False, width: int = 32, height: int = 24, seed: int = 0) -> dict:
    """A valid message of ``msg_type`` (see ``schemas/<msg_type>.json``)."""
    head = {"schema_version": 1, "stamp_ns": int(stamp_ns), "seq": int(seq)}
    src = lambda key: [{"key": key, "seq": int(seq)}]  # noqa: E731
    n = 5
    t = [int(stamp_ns) + i * 33_000_000 for i in range(n)]
    if msg_type == "camera_frame":
        if images:
            from pickassist.bus.images import encode_jpeg, encode_png16
            rng = np.random.default_rng(seed)
            color = encode_jpeg(rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
            depth = encode_png16(rng.integers(300, 2000, (height, width), dtype=np.uint16))
        else:
            color, depth = b"\xff\xd8\xff\xd9", b"\x89PNG\r\n\x1a\n"
        return {**head, "camera": "hand",
                "color": {"encoding": "jpeg", "width": width, "height": height, "data": color},
                "depth": {"encoding": "png16", "width": width, "height": height, "data": depth},
                "depth_unit_m": 0.001,
                "intrinsics": {"fx": 300.0, "fy": 300.0, "cx": width / 2, "cy": height / 2},
                "pose": {"position": [0.0, -0.6, 1.2], "orientation": [0.0, 0.0, 0.0, 1.0]}}
    if msg_type == "hand_observation":
        return {**head, "inputs": src(key_for("camera_frame", name="hand")), "side": "right", "detected": True,
                "position": [0.42, -0.13, 0.91], "confidence": 0.87, "camera": "hand",
                "box": [101.0, 64.0, 161.0, 130.0]}
    if msg_type == "obstacle":
        return {**head, "inputs": src(key_for("camera_frame", name="scene")), "detected": True, "center": [0.6, 0.1, 0.06],
                "size": [0.3, 0.14, 0.185], "yaw": 0.0, "confidence": 0.9}
    if msg_type == "grasp_set":
        return {**head, "inputs": src(key_for("camera_frame", name="scene")), "objects": [
            {"object": "screwdriver", "candidates": [
                {"pose": _POSE, "width": 0.03, "score": 0.8, "part": "handle"}]}]}
    if msg_type == "task_intent":
        return {**head, "inputs": src(key_for("hand_observation", side="right")),
                "probabilities": {"OHTH_screwdriver": 0.1, "OHTH_screw": 0.1, "OHTR_screwdriver": 0.1, "OCWC": 0.7},
                "decided": "OCWC"}
    if msg_type == "human_prediction":
        mean = np.linspace([0.4, 0.0, 0.9], [0.6, 0.1, 0.8], n)
        return {**head, "inputs": src(key_for("hand_observation", side="right")) + [{"key": key_for("obstacle"), "seq": 0}], "task": "OCWC",
                "phase": 0.3, "phase_index": 30, "times_ns": t, "mean": mean.tolist(),
                "std": pack_array(np.full((n, 3), 0.01))}
    if msg_type == "robot_plan":
        pos = np.linspace([0.3, 0.2, 0.5], [0.5, 0.0, 0.3], n)
        return {**head, "inputs": src(key_for("human_prediction")), "task": "OCWC", "subtask": "PUO", "times_ns": t,
                "positions": pack_array(pos), "orientations": [[0.0, 0.0, 0.0, 1.0]] * n,
                "gripper": [0.08] * n}
    if msg_type == "robot_state":
        return {**head, "inputs": src(key_for("robot_plan")),
                "joints": {"names": ["shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3"],
                           "positions": [0.0, -1.57, 1.57, -1.57, -1.57, 0.0], "velocities": [0.0] * 6},
                "ee_pose": _POSE, "gripper": {"width": 0.08, "closed": False}, "held_object": None,
                "task": "OCWC", "subtask": "PUO", "mode": "following"}
    if msg_type == "task_status":
        return {**head, "task": "OCWC", "subtask": "PUO", "subtask_index": 0, "progress": 0.5,
                "state": "running", "event": "grasped", "detail": "cloth corner grasped"}
    if msg_type == "diagnostic":
        key = key_for("camera_frame", name="hand")
        return {**head, "service": "tracker", "level": "warning", "code": "bad_input",
                "message": f"{key}: data.color must be object", "key": key, "count": 1}
    if msg_type == "sim_truth":
        return {**head, "task": "OCWC", "phase": 0.3, "hand": [0.42, -0.13, 0.91],
                "obstacle": {"center": [0.6, 0.1, 0.06], "size": [0.3, 0.14, 0.185]},
                "objects": {"screwdriver": _POSE}, "seed": seed}
    raise KeyError(msg_type)
