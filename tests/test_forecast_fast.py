"""The predictor's hot-path shortcuts give the same floats as the plain computation."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from pickassist.demos.synth import synth_ocwc
from pickassist.forecast import ForecastConfig, IndexForecaster, observe


@pytest.fixture(scope="module")
def setup():
    ds = synth_ocwc(seed=2, n_per_env=2)
    train = ds.subset(list(range(len(ds.demos) - 1)))
    return IndexForecaster(train, kind="eipromp", config=ForecastConfig(n_basis=15)), ds.demos[-1]


def _fresh(model):
    """A copy of a primitive without any kept compression."""
    m = copy.copy(model)
    m.promp = copy.copy(model.promp)
    m.promp.__dict__.pop("_last_compressed", None)
    return m


def test_scoring_then_conditioning_equals_conditioning_alone(setup):
    fc, demo = setup
    t, h, _ = observe(demo, 0.5)
    est = fc.estimate_phase(t, h)
    plain = _fresh(fc.model)
    ll = fc.log_likelihood(est)  # keeps the compression
    hit = fc.forecast(t, h, env=demo.env, estimate=est)
    fc.model, kept = plain, fc.model
    try:
        ref = fc.forecast(t, h, env=demo.env, estimate=est)
        assert fc.log_likelihood(est) == ll
    finally:
        fc.model = kept
    for a, b in ((hit.human_mean, ref.human_mean), (hit.human_cov, ref.human_cov),
                 (hit.robot_mean, ref.robot_mean), (hit.robot_cov, ref.robot_cov)):
        assert a.tobytes() == b.tobytes()


def test_a_different_observation_is_compressed_again(setup):
    fc, demo = setup
    t, h, _ = observe(demo, 0.6)
    est = fc.estimate_phase(t, h)
    z = np.asarray(est.indices, float) / (fc.config.n_points - 1)
    y = est.observation.human
    a = fc.model.promp._compress(z, y, fc.model.human_dofs, 1e-4)
    assert fc.model.promp._compress(z.copy(), y.copy(), fc.model.human_dofs, 1e-4) is a
    b = fc.model.promp._compress(z, y + 1e-9, fc.model.human_dofs, 1e-4)
    c = fc.model.promp._compress(z, y, fc.model.human_dofs, 2e-4)
    assert b is not a and c is not a and not np.array_equal(b.y, a.y) and c.log_const != a.log_const
    with pytest.raises(ValueError):
        a.blocks[0, 0, 0] = 1.0  # kept arrays are read-only


def test_robot_covariance_on_demand_equals_the_eager_one(setup):
    fc, demo = setup
    t, h, _ = observe(demo, 0.4)
    f = fc.forecast(t, h, env=demo.env)
    post = fc.model.condition(np.asarray(f.observed_phases), fc.estimate_phase(t, h).observation.human,
                              noise=fc.config.obs_noise, env=np.asarray(demo.env, float))
    eager = post.predict(fc.z)
    lazy = f.robot_cov
    assert lazy.shape == (fc.config.n_points, 3, 3) and lazy.tobytes() == eager.robot_cov.tobytes()
    assert f.robot_cov is lazy  # computed once
    assert post.predict(fc.z, robot_cov=False).robot_cov is None
