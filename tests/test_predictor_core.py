"""The predictor's pure core on streams of hand samples built from held-out demonstrations
and on the hands of recorded cell runs (tests/recordings/cases)."""

from pathlib import Path

import msgpack
import numpy as np
import pytest

from pickassist.demos.synth import synth_assembly_all, synth_ocwc
from pickassist.models import train
from pickassist.predictor_core import PredictorCore

RATE = 30.0
T0 = 1_000_000_000_000


@pytest.fixture(scope="module")
def setup():
    ocwc = synth_ocwc(seed=5, n_per_env=4)
    asm = synth_assembly_all(seed=5, n_demos=10)
    held = {"OCWC": ocwc.demos[17]}
    for label, sub in asm.by_task().items():
        held[label] = sub.demos[-1]
    keep_asm = [i for i, d in enumerate(asm.demos) if d is not held[d.task]]
    models = train({"ocwc": ocwc.subset([i for i in range(len(ocwc.demos)) if i != 17]),
                    "asm": asm.subset(keep_asm)})
    return models, held


def stream(demo, rest_s=1.0):
    """Hand messages: resting at the start, the demo at its timing, resting at the end."""
    pre = int(rest_s * RATE)
    samples = [(T0 + int(i / RATE * 1e9), demo.human[0]) for i in range(pre)]
    start = T0 + int(pre / RATE * 1e9)
    samples += [(start + int(t * 1e9), h) for t, h in zip(demo.t - demo.t[0], demo.human)]
    last = samples[-1][0]
    samples += [(last + int(i / RATE * 1e9), demo.human[-1]) for i in range(1, pre)]
    msgs = [{"stamp_ns": s, "seq": k, "detected": True, "position": [float(v) for v in p],
             "confidence": 0.9, "side": "right"} for k, (s, p) in enumerate(samples)]
    return msgs, start, start + int(demo.duration * 1e9)


def obstacle_of(demo, seq=7):
    return {"stamp_ns": T0, "seq": seq, "detected": True, "center": [0.1, 0.0, 0.8],
            "size": [0.30, float(demo.env[0]), float(demo.env[1])], "confidence": 0.95}


def run(core, msgs):
    outs = []
    for m in msgs:
        outs.append(core.on_hand(m, "hands/right"))
    return outs


CELL_NAME = {"OCWC": "OCWC", "handover_screwdriver": "OHTH_screwdriver",
             "handover_screw": "OHTH_screw", "fetch_screwdriver": "OHTR_screwdriver"}


@pytest.mark.parametrize("label", list(CELL_NAME))
def test_recognises_the_task_early_and_predicts_the_rest(setup, label):
    models, held = setup
    demo = held[label]
    core = PredictorCore(models)
    if label == "OCWC":
        core.on_obstacle(obstacle_of(demo), "env/obstacle")
    msgs, start, end = stream(demo, rest_s=1.5)
    decided, at_half = [], None
    for m, out in zip(msgs, run(core, msgs)):
        if not out:
            continue
        types = [t for t, _ in out]
        assert types == ["robot_plan", "task_intent", "human_prediction"]  # the plan first
        plan, intent, human = (o for _, o in out)
        assert abs(sum(intent["probabilities"].values()) - 1.0) < 1e-9
        ratio = (m["stamp_ns"] - start) / (end - start)
        decided.append((ratio, intent["decided"]))
        assert human["inputs"][0] == {"key": "hands/right", "seq": m["seq"]}
        assert np.all(np.diff(plan["times_ns"]) >= 0) and len(plan["positions"]) == len(plan["times_ns"])
        if at_half is None and ratio >= 0.5:
            at_half = human
    want = CELL_NAME[label]
    # Decided for the right task before the person's motion is half done, and kept.
    assert [d for r, d in decided if r >= 0.5] == [want] * len([r for r, _ in decided if r >= 0.5])
    # Half-way through, the prediction ends where the hand will end, about when it will.
    assert np.linalg.norm(np.array(at_half["mean"][-1]) - demo.human[-1]) < 0.05
    assert abs(at_half["times_ns"][-1] - end) < 0.5e9
    assert not core.moving  # the rest at the end closed the motion


def test_eipromp_only_once_an_obstacle_is_known_and_the_output_says_so(setup):
    models, held = setup
    demo = held["OCWC"]
    msgs, _, _ = stream(demo)
    core = PredictorCore(models)
    outs = run(core, msgs[:60])
    labels = {dict(o)["human_prediction"]["model"] for o in outs if o}
    assert labels == {"ipromp"}
    core.on_obstacle(obstacle_of(demo, seq=11), "env/obstacle")
    outs = [o for o in run(core, msgs[60:]) if o]
    human = dict(outs[0])["human_prediction"]
    assert human["model"] == "eipromp" and human["env"] == pytest.approx(list(demo.env))
    assert {"key": "env/obstacle", "seq": 11} in human["inputs"]


def test_same_inputs_give_byte_identical_outputs(setup):
    models, held = setup
    msgs, _, _ = stream(held["handover_screw"])
    a = [msgpack.packb(o) for o in run(PredictorCore(models), msgs)]
    b = [msgpack.packb(o) for o in run(PredictorCore(models), msgs)]
    assert a == b and any(len(x) > 10 for x in a)


def test_out_of_order_and_undetected_samples_are_ignored(setup):
    models, held = setup
    msgs, _, _ = stream(held["OCWC"])
    core = PredictorCore(models)
    run(core, msgs[:50])
    stale = dict(msgs[10], seq=999)
    assert core.on_hand(stale, "hands/right") == []
    lost = dict(msgs[50], detected=False, position=None)
    assert core.on_hand(lost, "hands/right") == []


def test_a_resting_hand_produces_nothing(setup):
    models, held = setup
    demo = held["OCWC"]
    rest = [{"stamp_ns": T0 + int(i / RATE * 1e9), "seq": i, "detected": True,
             "position": [float(v) + 0.001 * np.sin(i) for v in demo.human[0]], "confidence": 0.9}
            for i in range(90)]
    core = PredictorCore(models)
    assert all(out == [] for out in run(core, rest)) and not core.moving


def test_priors_must_cover_every_task(setup):
    models, _ = setup
    with pytest.raises(ValueError, match="priors"):
        PredictorCore(models, priors={"OCWC": 1.0})


def test_plan_orientation_is_the_robots_home_tool_orientation():
    from pickassist.predictor_core import GRIPPER_DOWN
    from pickassist.robot.arm import down_quat

    np.testing.assert_allclose(GRIPPER_DOWN, down_quat(), atol=1e-12)


def test_plans_are_evenly_timed(setup):
    models, held = setup
    msgs, _, _ = stream(held["handover_screwdriver"])
    plans = [dict(o)["robot_plan"] for o in run(PredictorCore(models), msgs) if o]
    assert plans
    for plan in plans:
        dt = np.diff(plan["times_ns"]) * 1e-9
        assert np.all(dt[:-1] == pytest.approx(0.05, abs=1e-9)) and 0 < dt[-1] <= 0.05 + 1e-9


def test_resting_jitter_and_a_single_jump_do_not_change_the_decision(setup):
    """Cell runs: the resting hand's tracker jitter (2 mm back along the phase axis) made the
    reach "not monotone" and the decision went to OCWC; a 5 cm tracker jump when the robot's
    gripper hid the glove decided OCWC on its one sample."""
    models, held = setup
    demo = held["handover_screwdriver"]
    msgs, start, end = stream(demo, rest_s=0.2)
    last = msgs[-1]
    extra = []
    p_end = np.asarray(last["position"], float)
    for k, dx in enumerate([0.002, 0.003, 0.002]):  # x is the (decreasing) phase axis
        extra.append(dict(last, seq=last["seq"] + 1 + k, stamp_ns=last["stamp_ns"] + (k + 1) * 33_000_000,
                          position=(p_end + [dx, 0.0, 0.0]).tolist()))
    outs = run(PredictorCore(models), msgs + extra)
    decided = {o["decided"] for out in outs for t, o in out if t == "task_intent"} - {None}
    assert decided == {"OHTH_screwdriver"}
    # a fresh core: the hand rests, jumps 5 cm for one sample, and comes back
    rest = np.asarray(demo.human[-1], float)
    jump = [dict(last, seq=k, stamp_ns=T0 + k * 100_000_000,
                 position=(rest + ([0.045, 0.021, 0.0] if k == 10 else [0.0, 0.0, 0.0])).tolist())
            for k in range(16)]
    outs = run(PredictorCore(models), jump)
    decided = {o["decided"] for out in outs for t, o in out if t == "task_intent"} - {None}
    assert decided == set()
    # a fresh core: the resting hand drifts 3 cm for four samples (the robot hides part of
    # the glove) - a "motion" at 2 % of a covering sweep decides nothing
    drift = [dict(last, seq=k, stamp_ns=T0 + k * 80_000_000,
                  position=(rest + ([0.024, 0.018, 0.003] if 10 <= k < 14 else [0.0, 0.0, 0.0])).tolist())
             for k in range(20)]
    outs = run(PredictorCore(models), drift)
    decided = {o["decided"] for out in outs for t, o in out if t == "task_intent"} - {None}
    assert decided == set()


def _first_decided(core, msgs):
    outs = run(core, msgs)
    intents = [o for out in outs for t, o in out if t == "task_intent"]
    return next(k for k, o in enumerate(intents) if o["decided"]), intents


def test_a_motion_only_one_task_starts_like_is_decided_on_one_sample(setup):
    """Where the start gate admits one task only (a covering starts where nothing else
    does), its posterior is 1 from the motion's first sample on: a second sample adds no
    evidence of the task.  It is decided on ``decide_samples_alone`` (1) sample, one
    sample sooner; a hand-over, which both hand-over tasks' starts admit, still needs two.
    A one-sample tracker jump at the covering's start decides nothing: its SUII phase
    passes ``decide_min_phase`` (2/99), but it is one sample (``decide_min_samples``)."""
    from pickassist.predictor_core import PredictorConfig

    models, held = setup
    for label, alone in (("OCWC", True), ("handover_screwdriver", False)):
        msgs, _, _ = stream(held[label], rest_s=0.5)
        cores = [PredictorCore(models), PredictorCore(models, PredictorConfig(decide_samples_alone=2))]
        if label == "OCWC":
            for c in cores:
                c.on_obstacle(obstacle_of(held[label]), "env/obstacle")
        (one, intents), (two, _) = (_first_decided(c, msgs) for c in cores)
        assert (len(cores[0].start_candidates(held[label].human[0])) == 1) == alone
        assert intents[one]["decided"] == CELL_NAME[label]
        assert two == (one + 1 if alone else one)
    rest = np.asarray(held["OCWC"].human[0], float)
    jump = [{"stamp_ns": T0 + k * 60_000_000, "seq": k, "detected": True, "confidence": 0.9, "side": "right",
             "position": (rest + ([0.045, 0.021, 0.0] if k == 10 else [0.0, 0.0, 0.0])).tolist()}
            for k in range(16)]
    core, decided, started = PredictorCore(models), set(), False
    for m in jump:
        decided |= {o["decided"] for t, o in core.on_hand(m, "hands/right") if t == "task_intent"}
        started |= core.candidates == ("OCWC",)
    assert started  # the jump did start a "motion" that only the covering admits
    assert decided - {None} == set()


def test_a_covering_and_a_fetch_are_decided_nearer_their_start(setup):
    """A motion from a start only one task admits starts 1 cm from where the hand rested
    (``start_distance_alone``) and is decided at 2 % of its phase (``decide_min_phase``) on
    its second sample or later: the covering and the fetch are decided with the hand half a
    centimetre or more nearer its start than with the 2 cm start and 5 % phase before."""
    from pickassist.predictor_core import PredictorConfig

    models, held = setup
    for label in ("OCWC", "fetch_screwdriver"):
        msgs, _, _ = stream(held[label], rest_s=0.5)
        start = np.asarray(held[label].human[0], float)
        moved = {}
        for name, cfg in (("now", PredictorConfig()),
                          ("before", PredictorConfig(start_distance_alone=0.02, decide_min_phase=0.05))):
            core = PredictorCore(models, cfg)
            if label == "OCWC":
                core.on_obstacle(obstacle_of(held[label]), "env/obstacle")
            k, intents = _first_decided(core, msgs)
            assert intents[k]["decided"] == CELL_NAME[label]
            sample = next(m for m in msgs if m["seq"] == intents[k]["inputs"][0]["seq"])
            moved[name] = float(np.linalg.norm(np.asarray(sample["position"]) - start))
        # (30 Hz: covering 2.0 against 4.0 cm, fetch 2.4 against 3.4 cm)
        assert 0.01 <= moved["now"] <= moved["before"] - 0.005 and moved["before"] >= 0.02, (label, moved)


def test_a_motion_starts_at_1_cm_where_one_task_starts_and_at_2_cm_where_both_hand_overs_do(setup):
    """``start_distance_alone`` (1 cm) where the start gate admits one task, ``start_distance``
    (2 cm) where it admits more: the hand stepping 1.5 cm from the covering's start starts a
    motion, from the hand-overs' start it does not (and 2.5 cm does)."""
    models, held = setup
    for label, step, starts in (("OCWC", 0.015, True), ("handover_screwdriver", 0.015, False),
                                ("handover_screwdriver", 0.025, True)):
        rest = np.asarray(held[label].human[0], float)
        core = PredictorCore(models)
        n_admitted = len(core.start_candidates(rest))
        assert (n_admitted == 1) == (label == "OCWC") and n_admitted >= 1
        msgs = [{"stamp_ns": T0 + k * 50_000_000, "seq": k, "detected": True, "confidence": 0.9, "side": "right",
                 "position": (rest + ([0.0, step, 0.0] if k >= 10 else [0.0, 0.0, 0.0])).tolist()}
                for k in range(12)]
        run(core, msgs)
        assert core.moving == starts, (label, step)


def test_a_motion_from_where_no_task_starts_decides_nothing(setup):
    """Cell runs (series final3, OHTH_screwdriver seeds 5 and 9): after the reach, the robot's
    gripper hid part of the resting glove and the tracked hand moved 4-5 cm over a few
    samples; that "motion" started at the end of the reach, where no task starts, and
    decided OHTR_screwdriver / OCWC.  The start gate leaves it without any output."""
    models, held = setup
    demo = held["handover_screwdriver"]
    msgs, start, end = stream(demo, rest_s=1.5)
    core = PredictorCore(models)
    outs = run(core, msgs)
    assert {o["decided"] for out in outs for t, o in out if t == "task_intent"} - {None} == {"OHTH_screwdriver"}
    assert not core.moving
    last = msgs[-1]
    rest = np.asarray(last["position"], float)
    # the recorded shift: 5 cm towards -x over 3 samples, held for 6, then back
    shift = np.array([-0.054, -0.025, -0.001])
    late = []
    for k in range(30):
        f = min(k, 3) / 3.0 if k < 10 else max(0.0, 1.0 - (k - 10) / 3.0)
        late.append(dict(last, seq=last["seq"] + 1 + k, stamp_ns=last["stamp_ns"] + (k + 1) * 90_000_000,
                         position=(rest + f * shift).tolist()))
    late_outs = run(core, late)
    assert core.start_candidates(rest) == ()
    assert all(out == [] for out in late_outs)
    # control: with the gate opened the same samples are a motion that some task wins
    from pickassist.predictor_core import PredictorConfig
    open_gate = PredictorCore(models, PredictorConfig(start_tolerance=10.0))
    run(open_gate, msgs)
    assert any(out for out in run(open_gate, late))


def test_the_start_gate_admits_each_tasks_own_start_and_a_next_task(setup):
    """Every held-out demonstration starts where its own task's start admits it; a second
    task after the first (hand-over, then the person hands the screwdriver back) is
    recognised as usual."""
    models, held = setup
    core = PredictorCore(models)
    for label, demo in held.items():
        assert CELL_NAME[label] in core.start_candidates(demo.human[0]), label
    a, _, _ = stream(held["handover_screwdriver"], rest_s=0.5)
    b, _, _ = stream(held["fetch_screwdriver"], rest_s=0.5)
    shift = a[-1]["stamp_ns"] + 2_000_000_000 - b[0]["stamp_ns"]  # 2 s without samples in between
    b = [dict(m, seq=len(a) + m["seq"], stamp_ns=m["stamp_ns"] + shift) for m in b]
    outs = run(core, a + b)
    decided = [o["decided"] for out in outs for t, o in out if t == "task_intent" and o["decided"]]
    assert decided and decided[0] == "OHTH_screwdriver" and decided[-1] == "OHTR_screwdriver"
    first_b = decided.index("OHTR_screwdriver")
    assert set(decided[:first_b]) == {"OHTH_screwdriver"} and set(decided[first_b:]) == {"OHTR_screwdriver"}


CASES = sorted((Path(__file__).parent / "recordings" / "cases").glob("*.mcap"))


@pytest.mark.parametrize("recording", CASES, ids=[c.stem for c in CASES])
def test_recorded_late_wrong_decisions_are_gone(recording):
    """The hands of cell runs that decided a wrong task after the hand-over (series final3,
    OHTH_screwdriver seeds 5 and 9; hands, obstacle, truth and the published intents kept,
    model ``tests/recordings/model.msgpack``): replayed through the core, only the
    scenario's task is decided, as early as it was; with the start gate opened (and the
    3 cm start distance those runs had) the recorded wrong decision comes back (what the
    cell published)."""
    from pickassist.models import load_model
    from pickassist.predictor_core import PredictorConfig
    from pickassist.recording.reader import iter_messages

    models, _ = load_model(Path(__file__).parent / "recordings" / "model.msgpack")
    msgs = list(iter_messages(recording, skip_invalid=True))
    task = next(m.message["task"] for m in msgs if m.msg_type == "sim_truth")
    recorded = [m.message for m in msgs if m.msg_type == "task_intent"]
    recorded_wrong = {i["decided"] for i in recorded} - {None, task}
    assert recorded_wrong  # the failure this test is about

    def replay(cfg):
        core = PredictorCore(models, cfg)
        out = []
        for m in msgs:
            if m.msg_type == "obstacle":
                core.on_obstacle(m.message, m.key)
            elif m.msg_type == "hand_observation":
                out += [o for t, o in core.on_hand(m.message, m.key) if t == "task_intent"]
        return out

    intents = replay(PredictorConfig())
    assert {i["decided"] for i in intents} - {None} == {task}
    first = next(i["stamp_ns"] for i in intents if i["decided"] == task)
    assert first == next(i["stamp_ns"] for i in recorded if i["decided"] == task)
    opened = replay(PredictorConfig(start_tolerance=10.0, start_distance=0.03))
    assert {i["decided"] for i in opened} - {None, task} == recorded_wrong


def test_a_decision_is_revised_only_on_revise_samples_in_a_row(setup, monkeypatch):
    """Cell run OHTH_screw seed 1: the posterior flipped to the screwdriver for two samples
    mid-reach and back.  Decided on ``decide_samples`` (2) samples, a task is replaced only
    after ``revise_samples`` (4) in a row of another one.  The likelihoods are scripted
    here; the motion is a real held-out reach."""
    import pickassist.predictor_core as pc

    models, held = setup
    msgs, start, end = stream(held["handover_screw"], rest_s=0.3)
    # per sample while moving: which task gets 0.99 (screw decided, a 2-sample flip that
    # must not revise it, then 4 samples of the screwdriver that must)
    script = ["OHTH_screw"] * 4 + ["OHTH_screwdriver"] * 2 + ["OHTH_screw"] * 3 + ["OHTH_screwdriver"] * 4
    calls = []

    def scripted(loglik, priors=None):
        best = script[min(len(calls), len(script) - 1)]
        calls.append(best)
        rest = (1.0 - 0.99) / (len(loglik) - 1)
        return {k: 0.99 if k == best else rest for k in loglik}

    monkeypatch.setattr(pc, "task_probabilities", scripted)
    outs = run(PredictorCore(models), msgs)
    decided = [o["decided"] for out in outs for t, o in out if t == "task_intent"][:len(script)]
    assert len(decided) == len(script)
    assert decided[:9] == [None] + ["OHTH_screw"] * 8  # the 2-sample flip did not revise it
    assert decided[9:12] == ["OHTH_screw"] * 3 and decided[12] == "OHTH_screwdriver"
    # each sample's plan is for the task decided on that very sample: the revising one
    # included, though the plan is computed before the candidates are scored when the
    # decision cannot change
    planned = [o["task"] for out in outs for t, o in out if t == "robot_plan"][:len(script)]
    assert planned[1:] == decided[1:]


def test_a_hand_resting_at_the_decided_tasks_end_never_revises_it(setup, monkeypatch):
    """Cell run OHTH_screw seed 1 (series of 2026-12-18): decided right mid-reach, then
    at the end of the reach 5 mm of tracker jitter of the resting hand gave the
    screwdriver 1.0 on the same resting samples, and 4 of them replaced the decision.
    Here the screwdriver is scripted to lead on every sample of the rest after the reach
    (the motion kept under way by long rest limits): the screw box stays decided."""
    import pickassist.predictor_core as pc
    from pickassist.predictor_core import PredictorConfig

    models, held = setup
    msgs, start, end = stream(held["handover_screw"], rest_s=1.5)
    resting_from = end + int(0.3e9)  # the 0.25 s speed window then holds resting samples only
    now = [0]

    def scripted(loglik, priors=None):
        best = "OHTH_screwdriver" if now[0] >= resting_from else "OHTH_screw"
        rest = (1.0 - 0.99) / (len(loglik) - 1)
        return {k: 0.99 if k == best else rest for k in loglik}

    monkeypatch.setattr(pc, "task_probabilities", scripted)
    core = PredictorCore(models, PredictorConfig(end_rest_s=5.0, stop_rest_s=5.0))
    intents = []
    for m in msgs:
        now[0] = m["stamp_ns"]
        intents += [(m["stamp_ns"], o) for t, o in core.on_hand(m, "hands/right") if t == "task_intent"]
    after = [o for s, o in intents if s >= resting_from]
    assert len(after) >= 30  # the scripted screwdriver led on a second of resting samples
    assert all(o["probabilities"]["OHTH_screwdriver"] == 0.99 for o in after)
    assert {o["decided"] for s, o in intents} - {None} == {"OHTH_screw"}


def _held_out_person(task, seed, rate=25.0):
    """Hand samples of the cell's held-out person ``seed`` (``pickassist scenario``'s
    1000 + seed), noise-free at ``rate``: resting 1 s, the reach, resting 1.6 s."""
    from pickassist.world_core.scenario import _demo

    h = _demo(task, (0.14, 0.185), {"source": "synth", "seed": seed, "index": seed % 10}, "test", None)
    pts = ([h.positions[0]] * int(rate) + [h.at(i / rate) for i in range(int(h.duration * rate) + 1)]
           + [h.positions[-1]] * int(1.6 * rate))
    return [{"stamp_ns": T0 + int(k / rate * 1e9), "seq": k, "detected": True,
             "position": [float(v) for v in p], "confidence": 0.9} for k, p in enumerate(pts)]


def _decisions(core, msgs):
    out = []
    for m in msgs:
        for t, o in core.on_hand(m, "hands/right"):
            if t == "task_intent" and o["decided"] and (not out or out[-1] != o["decided"]):
                out.append(o["decided"])
    return out


def test_a_hand_resting_short_of_the_decided_tasks_end_revises_it():
    """Held-out person 1006 (cell runs OHTH_screw seed 6, failed in every series): the
    screw-box reach ends where a screwdriver reach is half done, and the screwdriver is
    decided mid-reach.  Resting there (the screwdriver's phase ~0.5, the screw box's
    ~0.8), the hand stopped short of the screwdriver's end at the screw box's:
    ``stopped_phase`` gives the screw box back.  Without it the screwdriver stays.  The
    cell's other held-out people (1000-1009) keep their one decision."""
    from pickassist.models import load_model
    from pickassist.predictor_core import PredictorConfig

    models, _ = load_model(Path(__file__).parent / "recordings" / "model.msgpack")
    msgs = _held_out_person("OHTH_screw", 1006)
    assert _decisions(PredictorCore(models), msgs)[-2:] == ["OHTH_screwdriver", "OHTH_screw"]
    assert _decisions(PredictorCore(models, PredictorConfig(stopped_phase=0.0)), msgs)[-1] == "OHTH_screwdriver"
    for task in ("OHTH_screw", "OHTH_screwdriver"):
        for seed in range(1000, 1010):
            if (task, seed) != ("OHTH_screw", 1006):
                assert _decisions(PredictorCore(models), _held_out_person(task, seed)) == [task], (task, seed)


def _all_scored_first(monkeypatch):
    """Make the core score every candidate before it plans (the order before the plan
    was moved ahead of the scoring)."""
    monkeypatch.setattr(PredictorCore, "_decision_holds", lambda self, resting, stamp: None)


@pytest.mark.parametrize("label", ["handover_screw", "handover_screwdriver", "OCWC", "fetch_screwdriver"])
def test_planning_before_scoring_gives_the_same_messages(setup, label, monkeypatch):
    """The decided task's plan, computed before the other candidates are scored, is the
    message the core gave when it scored every task first, and so are the intent and the
    human prediction, sample by sample."""
    models, held = setup
    demo = held[label]
    msgs, _, _ = stream(demo, rest_s=0.5)

    def outputs():
        core = PredictorCore(models)
        if label == "OCWC":
            core.on_obstacle(obstacle_of(demo), "env/obstacle")
        return [sorted(out, key=lambda to: to[0]) for out in run(core, msgs)]

    staged = outputs()
    with monkeypatch.context() as mp:
        _all_scored_first(mp)
        reference = outputs()
    assert sum(1 for out in staged if out) > 10
    assert staged == reference


def _first_outputs(core, msgs, monkeypatch):
    """Per sample that gives outputs: (decided before it, the candidates at its first
    output, that output, whether any task was scored before it, the types of the rest,
    whether any was scored by the end)."""
    from pickassist.forecast import IndexForecaster

    scored = []
    real = IndexForecaster.log_likelihood
    monkeypatch.setattr(IndexForecaster, "log_likelihood",
                        lambda self, est: scored.append(1) or real(self, est))
    for m in msgs:
        decided_before = core._decided
        gen = core.outputs(m, "hands/right")
        scored.clear()
        first = next(gen, None)
        if first is None:
            continue
        candidates, early_scored = core.candidates, bool(scored)
        yield decided_before, candidates, first, early_scored, [t for t, _ in gen], bool(scored)


def test_a_decided_plan_is_out_before_the_other_candidates_are_scored(setup, monkeypatch):
    """Both hand-over tasks start at the same place, so both stay candidates for the whole
    reach; once one is decided (and cannot be replaced on the sample) the plan is the
    first output, yielded before any task's likelihood is computed."""
    models, held = setup
    msgs, _, _ = stream(held["handover_screwdriver"], rest_s=0.5)
    core = PredictorCore(models)
    early = 0
    for decided_before, candidates, first, early_scored, rest, scored in _first_outputs(core, msgs, monkeypatch):
        assert first[0] == "robot_plan"
        if decided_before is not None and len(candidates) > 1:
            assert not early_scored  # nothing scored yet
            early += 1
        assert rest == ["task_intent", "human_prediction"]
        assert scored  # the intent's probabilities: every candidate scored after the plan
    assert early > 5


@pytest.mark.parametrize("label", ["OCWC", "fetch_screwdriver"])
def test_a_motion_only_one_task_starts_like_is_planned_before_it_is_scored(setup, label, monkeypatch):
    """The covering and the fetch each start where no other task does: their plan is the
    first output from the motion's first plan on, decided or not, yielded before the
    candidate's likelihood is computed (the same messages: the test above)."""
    models, held = setup
    demo = held[label]
    msgs, _, _ = stream(demo, rest_s=0.5)
    core = PredictorCore(models)
    if label == "OCWC":
        core.on_obstacle(obstacle_of(demo), "env/obstacle")
    undecided = 0
    for decided_before, candidates, first, early_scored, rest, scored in _first_outputs(core, msgs, monkeypatch):
        assert len(candidates) == 1, candidates
        assert first[0] == "robot_plan" and first[1]["task"] == candidates[0]
        assert not early_scored
        undecided += decided_before is None
        assert rest == ["task_intent", "human_prediction"]
        assert scored
    assert undecided >= 1  # the first plans, before the decision


def test_the_warm_up_plans_for_every_task(setup):
    from pickassist.predictor_warmup import warm_up

    models, _ = setup
    done = warm_up(models)
    assert set(done["plans"]) == set(models)
    assert all(n > 0 for n in done["plans"].values()), done  # each task's forecast path ran


def test_a_warmed_up_model_predicts_the_same_bytes(setup, tmp_path):
    # The service warms its models up before serving; the replay regression compares a
    # fresh core with what that warmed service published, so nothing may change.
    from pickassist.forecast import ForecastConfig
    from pickassist.models import load_model, save_model
    from pickassist.predictor_warmup import warm_up

    models, held = setup
    path = save_model(tmp_path / "m.msgpack", models, ForecastConfig(), {"synthetic": "0" * 64})
    cold, _ = load_model(path)
    warm, _ = load_model(path)
    warm_up(warm)

    def outputs(m):
        out = []
        for label, demo in held.items():
            core = PredictorCore(m)
            if label == "OCWC":
                core.on_obstacle(obstacle_of(demo), "env/obstacle")
            out += [msgpack.packb(o) for outs in run(core, stream(demo)[0]) for _, o in outs]
        return out

    a = outputs(cold)
    assert len(a) > 100
    assert a == outputs(warm)
