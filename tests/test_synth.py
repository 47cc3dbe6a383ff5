"""Synthetic demonstration sets: determinism and the properties their docstrings state."""

from __future__ import annotations

import numpy as np
import pytest

from pickassist.demos.format import demo_set_hash, load_demo_set, save_demo_set
from pickassist.demos.stats import phase_distribution_kl, time_scaling_factors
from pickassist.demos.synth import ASSEMBLY_TASKS, synth_assembly, synth_assembly_all, synth_ocwc
from pickassist.geometry import CELL, OBSTACLE_GRID, obstacle_box
from pickassist.phase.suii import SUII

NOISE_TOL = 0.01  # 5 sigma of the 2 mm tracker noise


@pytest.fixture(scope="module")
def ocwc():
    return synth_ocwc(seed=0)


def test_ocwc_layout(ocwc):
    assert len(ocwc.demos) == 90
    assert ocwc.task == "OCWC" and ocwc.tasks == ["OCWC"]
    assert ocwc.human_columns == ("hand_x", "hand_y", "hand_z")
    assert ocwc.robot_columns == ("ee_x", "ee_y", "ee_z")
    assert ocwc.env_names == ("width", "height")
    assert ocwc.phase_axis == "hand_y"
    for k, d in enumerate(ocwc.demos):
        assert tuple(d.env) == OBSTACLE_GRID[k // 10]
        assert d.name == f"ocwc_env{k // 10 + 1}_{k + 1:02d}"


def test_ocwc_deterministic_per_seed():
    assert demo_set_hash(synth_ocwc(seed=4)) == demo_set_hash(synth_ocwc(seed=4))
    assert demo_set_hash(synth_ocwc(seed=4)) != demo_set_hash(synth_ocwc(seed=5))
    # A demo does not depend on how many others are drawn.
    small = synth_ocwc(seed=4, n_per_env=2)
    big = synth_ocwc(seed=4)
    np.testing.assert_array_equal(small.demos[2].human, big.demos[10].human)


def test_ocwc_rate(ocwc):
    for d in ocwc.demos:
        np.testing.assert_allclose(np.diff(d.t), 1 / 30, rtol=1e-9)
        assert d.t[0] == 0.0


def test_ocwc_y_strictly_increasing_shared_start_end(ocwc):
    for d in ocwc.demos:
        assert np.all(np.diff(d.human[:, 1]) > 0), d.name
        np.testing.assert_allclose(d.human[0], CELL.covering_start, atol=NOISE_TOL)
        np.testing.assert_allclose(d.human[-1], CELL.covering_end, atol=NOISE_TOL)
        assert d.human[0, 1] == CELL.covering_start[1] and d.human[-1, 1] == CELL.covering_end[1]


def test_ocwc_clears_box_with_human_margin(ocwc):
    margins = []
    for d in ocwc.demos:
        box = obstacle_box(*d.env)
        over = box.contains_xy(d.human)
        assert over.sum() >= 1, d.name  # the 7 cm box is crossed in a few frames at 30 Hz
        clearance = d.human[over, 2] - box.top_z
        assert clearance.min() > 0.03 - NOISE_TOL and clearance.max() < 0.08 + NOISE_TOL, d.name
        r_over = box.contains_xy(d.robot)  # the robot goes over the box too
        assert np.all(d.robot[r_over, 2] > box.top_z + 0.02)
        margins.append(np.median(clearance))
    margins = np.array(margins)
    assert margins.std() > 0.008  # the margin varies per demo (U(0.03, 0.08))


def test_ocwc_robot_is_shifted_hand(ocwc):
    off = np.asarray(CELL.covering_robot_offset)
    for d in ocwc.demos:
        diff = d.robot - d.human - off
        assert np.abs(diff).max() < NOISE_TOL
        np.testing.assert_array_equal(diff[:, 1], 0.0)  # y carries no tracker noise
        assert abs(diff[:, [0, 2]].mean()) < 0.002


def test_ocwc_smooth_velocity(ocwc):
    """Minimum-jerk-like: slow at both ends, one speed peak in the middle part."""
    for d in ocwc.demos:
        vy = np.gradient(d.human[:, 1], d.t)
        n = len(vy)
        assert vy[0] < 0.1 * vy.max() and vy[-1] < 0.1 * vy.max()
        assert 0.2 * n < np.argmax(vy) < 0.8 * n


def test_ocwc_bigger_boxes_take_longer(ocwc):
    dur = np.array([d.duration for d in ocwc.demos]).reshape(9, 10).mean(axis=1)
    small, big = dur[0], dur[-1]  # (0.07, 0.117) vs (0.21, 0.259)
    assert big > 1.3 * small
    heights = np.array([h for _, h in OBSTACLE_GRID])
    assert np.corrcoef(heights, dur)[0, 1] > 0.8


def test_ocwc_phase_distribution_neither_gaussian_nor_uniform(ocwc):
    kl = phase_distribution_kl(ocwc)
    assert kl["n"] == 90 and kl["bins"] == 9 and sum(kl["histogram"]) == 90
    assert kl["kl_gaussian"] > 0.03 and kl["kl_uniform"] > 0.05
    assert kl["alpha_skewness"] > 0.2
    alpha = time_scaling_factors(ocwc)
    assert alpha.mean() == pytest.approx(kl["alpha_mean"])


def test_kl_estimator_on_known_distributions():
    """The estimator itself: near 0 against the matching reference, large against the other."""
    from pickassist.demos.format import Demo, DemoSet

    def set_from_durations(durs):
        demos = [Demo(f"d{k}", np.array([0.0, T / 2, T]), np.zeros((3, 1)), np.zeros((3, 1)),
                      np.zeros(0), "x", f"d{k}.csv") for k, T in enumerate(durs)]
        return DemoSet("x", ("h",), ("r",), (), tuple(demos), None)

    rng = np.random.default_rng(0)
    # alpha = mean / T: draw alpha, set T = 1/alpha (the mean then rescales alpha, which
    # does not change either KL)
    gauss = phase_distribution_kl(set_from_durations(1.0 / rng.normal(1.0, 0.05, 4000)), bins=20)
    unif = phase_distribution_kl(set_from_durations(1.0 / rng.uniform(0.8, 1.2, 4000)), bins=20)
    assert gauss["kl_gaussian"] < 0.02 and gauss["kl_uniform"] > 0.5
    assert unif["kl_uniform"] < 0.02 and unif["kl_gaussian"] > 0.05


def test_ocwc_suii_fits(ocwc):
    suii = SUII(axis=ocwc.phase_axis_index).fit([(d.t, d.human, d.robot) for d in ocwc.demos])
    assert suii.reference.shape == (100, 3)
    d = ocwc.demos[17]
    cut = len(d.t) // 2
    est = suii.estimate(d.t[:cut], d.human[:cut])
    assert abs(est.index_last - suii.true_index(d.t, d.human, d.t[cut - 1])) <= 5


def test_ocwc_round_trip_on_disk(tmp_path, ocwc):
    save_demo_set(ocwc, tmp_path / "o")
    assert demo_set_hash(load_demo_set(tmp_path / "o")) == demo_set_hash(ocwc)


@pytest.mark.parametrize("task", ASSEMBLY_TASKS)
def test_assembly_task(task):
    ds = synth_assembly(task, seed=0)
    assert len(ds.demos) == 10 and ds.tasks == [task] and ds.env_names == ()
    assert ds.phase_axis == "hand_x"
    tool = CELL.screw_box_xy if task == "handover_screw" else CELL.screwdriver_xy
    for d in ds.demos:
        assert d.env.shape == (0,)
        assert np.all(np.diff(d.human[:, 0]) < 0), d.name  # reaching towards the robot
        # The robot starts above the tool's place and ends where the hand ends.
        np.testing.assert_allclose(d.robot[0, :2], tool, atol=1e-9)
        assert d.robot[0, 2] > CELL.table_top_z
        np.testing.assert_allclose(d.robot[-1], d.human[-1], atol=NOISE_TOL)
        assert 0.6 < d.duration < 3.0
    assert demo_set_hash(synth_assembly(task, seed=0)) == demo_set_hash(ds)
    assert demo_set_hash(synth_assembly(task, seed=1)) != demo_set_hash(ds)


def test_assembly_tasks_have_distinct_hand_paths():
    ends = {task: np.mean([d.human[-1] for d in synth_assembly(task).demos], axis=0)
            for task in ASSEMBLY_TASKS}
    starts = {task: np.mean([d.human[0] for d in synth_assembly(task).demos], axis=0)
              for task in ASSEMBLY_TASKS}
    for a in ASSEMBLY_TASKS:
        for b in ASSEMBLY_TASKS:
            if a < b:
                sep = np.linalg.norm(ends[a] - ends[b]) + np.linalg.norm(starts[a] - starts[b])
                assert sep > 0.08, (a, b)


def test_assembly_all(tmp_path):
    ds = synth_assembly_all(seed=0)
    assert len(ds.demos) == 30 and ds.task == "assembly"
    assert ds.tasks == sorted(ASSEMBLY_TASKS)
    assert {k: len(v.demos) for k, v in ds.by_task().items()} == {t: 10 for t in ASSEMBLY_TASKS}
    save_demo_set(ds, tmp_path / "a")
    back = load_demo_set(tmp_path / "a")
    assert [d.task for d in back.demos] == [d.task for d in ds.demos]
    assert demo_set_hash(back) == demo_set_hash(ds)


def test_unknown_assembly_task():
    with pytest.raises(ValueError, match="unknown assembly task"):
        synth_assembly("juggle")


@pytest.mark.parametrize("task", ASSEMBLY_TASKS)
def test_taught_robot_paths_keep_clear_of_the_box_on_the_table(task):
    """The scenarios' worlds keep the covering box (Table 1 env 5) on the table; a robot
    path a person taught would not graze it: the tool centre point stays 4 cm away (the
    gripper reaches ~3 cm around it; the generator aims at 6 cm, ASSEMBLY_BOX_CLEARANCE).
    Its ends are the tool's place and the person's hand, where they are."""
    from pickassist.geometry import obstacle_box

    box = obstacle_box(0.14, 0.185)
    for seed in (0, 1000, 1002, 1008, 1009):
        for d in synth_assembly(task, seed=seed).demos:
            r = d.robot
            # away from its ends (the tool's place, the person's hand: where they are)
            inner = r[(np.linalg.norm(r - r[0], axis=1) > 0.1) & (np.linalg.norm(r - r[-1], axis=1) > 0.1)]
            assert len(inner) > 5 and float(box.distance(inner).min()) > 0.045, (task, seed, d.name)
