"""Replay regression: a recording's inputs through a service's core reproduce its outputs.

DESIGN §3: fed the recorded messages in recorded order, the predictor's pure core must
publish exactly what the predictor published in the run.  Where two input streams
interleave (``hands/right`` and ``env/obstacle``) the order the predictor saw is not the
order the recorder saw; the outputs say which obstacle message each one used
(``inputs``), so the replay hands the core that obstacle before the hand sample that
used it.

The kept recordings hold the hand camera's frames of the tracker's first second only
(``KEEP_FRAMES``, ~270 KB).  The tracker's core is
stateful (its Kalman filter, the glove's recent area), so it is replayed from its first
frame over those frames, and must reproduce its ``hands/<side>`` messages exactly.  The
obstacle's core measures each frame on its own (RANSAC seeded per frame): each kept
``env/obstacle`` message is replayed from the scene frame and the ``robot/state`` it
names (``KEEP_OBSTACLE_FRAMES`` of them: the first and the last ones, where the arm
works beside the box).

``pickassist regress regenerate`` re-records the scenarios into ``tests/recordings/``
when behaviour changes on purpose and prints what changed; ``pickassist regress check``
replays them.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from pickassist.bus.keys import key_for, subscription_key
from pickassist.bus.runtime import taken_in
from pickassist.models import load_model
from pickassist.predictor_core import PredictorCore
from pickassist.recording.reader import iter_messages
from pickassist.recording.writer import RecordingWriter

__all__ = ["ReplayResult", "replay_predictor", "replay_tracker", "replay_obstacle", "trim_recording",
           "PREDICTOR_OUTPUTS"]

PREDICTOR_OUTPUTS = ("task_intent", "human_prediction", "robot_plan")
OUTPUT_KEYS = {t: key_for(t) for t in ("task_intent", "human_prediction", "robot_plan")}
KEEP_KEYS = tuple(subscription_key(t) for t in ("hand_observation", "obstacle", "task_intent", "human_prediction",
                                                 "robot_plan", "robot_state", "task_status", "sim_truth",
                                                 "grasp_set", "diagnostic"))
OBSTACLE_KEY = key_for("obstacle")
TRACKER_CAMERA_KEY = key_for("camera_frame", name="hand")
KEEP_FRAMES = 12
"""Hand-camera frames kept: the tracker's first 12 (about a second at the ~11 frames/s
the loaded world renders; the first two came 2.9 s apart in a cell run, while the world
started up, so the count is fixed, not the time)."""
OBSTACLE_CAMERA_KEY = key_for("camera_frame", name="scene")
KEEP_OBSTACLE_FRAMES = (2, 4)
"""Scene frames kept: those of the first 2 and the last 4 ``env/obstacle`` messages
(~19 KB each)."""


@dataclass
class ReplayResult:
    recorded: dict[str, int]
    produced: dict[str, int]
    mismatches: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.mismatches and self.recorded == self.produced


def _strip(msg: dict) -> dict:
    return {k: v for k, v in msg.items() if k != "schema_version"}


def _differs(result: ReplayResult, key: str, recorded: dict, produced: dict, max_mismatches: int) -> bool:
    """Note a field difference of one output in ``result``; True once there are enough."""
    if _strip(recorded) != _strip(produced):
        diff = sorted(k for k in set(recorded) | set(produced)
                      if recorded.get(k) != produced.get(k) and k != "schema_version")
        result.mismatches.append(f"{key} seq {recorded['seq']}: fields {diff} differ")
    return len(result.mismatches) >= max_mismatches


def replay_predictor(recording: str | Path, model: str | Path, max_mismatches: int = 5) -> ReplayResult:
    """Feed a recording's hand and obstacle messages to a fresh core; compare outputs."""
    models, _ = load_model(model)
    core = PredictorCore(models)
    hands, obstacles = [], {}
    recorded: dict[str, list[dict]] = {t: [] for t in PREDICTOR_OUTPUTS}
    for m in iter_messages(recording, skip_invalid=True):
        if m.msg_type in recorded:
            recorded[m.msg_type].append(m.message)
        elif not taken_in(m):  # (what the live predictor never took in)
            continue
        elif m.msg_type == "hand_observation":
            hands.append((m.key, m.message))
        elif m.msg_type == "obstacle":
            obstacles[m.message["seq"]] = (m.key, m.message)
    for t in recorded:
        recorded[t].sort(key=lambda msg: msg["seq"])
    # Which obstacle the predictor had when it handled each hand sample.
    obstacle_for: dict[tuple[str, int], int] = {}
    for msg in recorded["human_prediction"]:
        ins = msg["inputs"]
        obs = [i["seq"] for i in ins if i["key"].endswith(OBSTACLE_KEY)]
        if obs:
            obstacle_for[(ins[0]["key"], ins[0]["seq"])] = obs[0]
    produced: dict[str, list[dict]] = {t: [] for t in PREDICTOR_OUTPUTS}
    current_obstacle = None
    for key, msg in sorted(hands, key=lambda km: (km[0], km[1]["seq"])):
        want = obstacle_for.get((key, msg["seq"]))
        if want is not None and want != current_obstacle and want in obstacles:
            okey, omsg = obstacles[want]
            core.on_obstacle(omsg, okey)
            current_obstacle = want
        for msg_type, out in core.on_hand(msg, key):
            out = dict(out, seq=len(produced[msg_type]))
            produced[msg_type].append(out)
    result = ReplayResult({t: len(v) for t, v in recorded.items()}, {t: len(v) for t, v in produced.items()})
    for t in PREDICTOR_OUTPUTS:
        for a, b in zip(recorded[t], produced[t]):
            if _differs(result, OUTPUT_KEYS[t], a, b, max_mismatches):
                return result
    return result


def replay_tracker(recording: str | Path, side: str = "right", max_mismatches: int = 5) -> ReplayResult:
    """Feed the kept hand-camera frames to a fresh tracker core; compare its hand messages.

    The frames are the ones the recorded ``hands/<side>`` messages name (the service
    tracks every frame it decodes and publishes one message for each; frames it dropped
    unread never reached its core), in the order of those messages, from the first one
    on, as far as the recording keeps frames.
    """
    from pickassist.perception.frames import decode_frame
    from pickassist.perception.tracker import HandTracker, TrackerConfig

    hand_key = key_for("hand_observation", side=side)
    frames: dict[int, dict] = {}
    recorded: list[dict] = []
    for m in iter_messages(recording, keys=(TRACKER_CAMERA_KEY, hand_key), skip_invalid=True):
        if m.msg_type == "camera_frame":
            frames[m.message["seq"]] = m.message
        elif m.msg_type == "hand_observation":
            recorded.append(m.message)
    recorded.sort(key=lambda msg: msg["seq"])
    kept = []
    for msg in recorded:
        if msg["inputs"][0]["seq"] not in frames:
            break
        kept.append(msg)
    result = ReplayResult({"hand_observation": len(kept)}, {"hand_observation": 0})
    if recorded and recorded[0]["seq"] != 0:
        result.mismatches.append(f"{hand_key}: the recording starts at seq {recorded[0]['seq']}, "
                                 "not at the tracker's first message")
        return result
    core = HandTracker(TrackerConfig(), side=side)
    for msg in kept:
        ref = msg["inputs"][0]
        frame = decode_frame(frames[ref["seq"]])
        out = dict(core.message(core.step(frame), frame, ref["key"]), seq=result.produced["hand_observation"])
        result.produced["hand_observation"] += 1
        if _differs(result, hand_key, msg, out, max_mismatches):
            break
    return result


def replay_obstacle(recording: str | Path, max_mismatches: int = 5) -> ReplayResult:
    """Measure each kept scene frame again, with the robot state its ``env/obstacle``
    message names; compare with that message (the publisher's ``seq`` aside)."""
    from pickassist.perception.frames import decode_frame
    from pickassist.perception.obstacle import ObstacleConfig, ObstacleEstimator
    from pickassist.perception.self_filter import RobotPose

    frames: dict[int, dict] = {}
    states: dict[tuple[str, int], dict] = {}
    recorded: list[dict] = []
    for m in iter_messages(recording, keys=(OBSTACLE_CAMERA_KEY, OBSTACLE_KEY, key_for("robot_state")),
                           skip_invalid=True):
        if m.msg_type == "camera_frame":
            frames[m.message["seq"]] = m.message
        elif m.msg_type == "obstacle":
            recorded.append(m.message)
        elif m.msg_type == "robot_state":
            states[(m.key, m.message["seq"])] = m.message
    kept = [msg for msg in sorted(recorded, key=lambda msg: msg["seq"]) if msg["inputs"][0]["seq"] in frames]
    result = ReplayResult({"obstacle": len(kept)}, {"obstacle": 0})
    core = ObstacleEstimator(ObstacleConfig())  # the service's: seed 0 (the self filter comes with a robot)
    for msg in kept:
        ref, *robot_ref = msg["inputs"]
        robot = None
        if robot_ref:
            key, seq = robot_ref[0]["key"], robot_ref[0]["seq"]
            if (key, seq) not in states:
                result.mismatches.append(f"env/obstacle seq {msg['seq']}: {key} seq {seq} is not in the recording")
                continue
            robot = RobotPose.from_message(states[(key, seq)], key)
        frame = decode_frame(frames[ref["seq"]])
        out = dict(core.message(core.measure(frame, robot), frame, ref["key"]), seq=msg["seq"])
        result.produced["obstacle"] += 1
        if _differs(result, OBSTACLE_KEY, msg, out, max_mismatches):
            break
    return result


def _obstacle_frames(src: str | Path, first_last: tuple[int, int]) -> set[int]:
    """Seqs of the scene frames of the first and last ``env/obstacle`` messages."""
    obs = sorted((m.message for m in iter_messages(src, keys=(OBSTACLE_KEY,), skip_invalid=True)
                  if m.msg_type == "obstacle"), key=lambda o: o["seq"])
    first, last = first_last
    chosen = obs[:first] + (obs[-last:] if last else [])
    return {o["inputs"][0]["seq"] for o in chosen if o["inputs"][0]["key"] == OBSTACLE_CAMERA_KEY}


def _tracker_frames(src: str | Path, count: int) -> set[int]:
    """Seqs of the hand-camera frames of the tracker's first ``count`` messages."""
    hands = sorted((m.message for m in iter_messages(src, keys=(subscription_key("hand_observation"),), skip_invalid=True)
                    if m.msg_type == "hand_observation"), key=lambda h: h["seq"])
    return {h["inputs"][0]["seq"] for h in hands[:count] if h["inputs"][0]["key"] == TRACKER_CAMERA_KEY}


def trim_recording(src: str | Path, dst: str | Path, keys=KEEP_KEYS,
                   frames: int = KEEP_FRAMES,
                   obstacle_frames: tuple[int, int] = KEEP_OBSTACLE_FRAMES) -> dict[str, int]:
    """Copy a recording without its camera frames, but for the hand camera's of the
    tracker's first ``frames`` messages and the scene camera's of the first and last
    ``obstacle_frames`` obstacle messages, and without any key not in ``keys``."""
    from pickassist.bus.keys import key_matches
    from pickassist.recording.reader import metadata

    meta = metadata(src).get("pickassist.run", {})
    meta = {k: v for k, v in meta.items() if k not in ("writer", "schema_version", "started_ns", "git_revision")}
    meta["trimmed_from"] = str(src)
    writer = RecordingWriter(dst, metadata=meta)
    frame_seqs = {TRACKER_CAMERA_KEY: _tracker_frames(src, frames) if frames > 0 else set(),
                  OBSTACLE_CAMERA_KEY: _obstacle_frames(src, obstacle_frames)}
    try:
        for m in iter_messages(src, decode=False):
            # (a recorded message's sequence is its seq: the frame's own)
            if any(key_matches(k, m.key) for k in keys) or m.sequence in frame_seqs.get(m.key, ()):
                writer.write(m.key, m.payload, m.log_time_ns, m.publish_time_ns, m.sequence)
    finally:
        writer.close()
    return dict(writer.counts)


def copy_model(model: str | Path, dst: str | Path) -> None:
    shutil.copyfile(model, dst)
