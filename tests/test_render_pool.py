"""The world's render worker processes: one per camera, each on its own."""

import time

import pytest

from pickassist.bus.images import decode_jpeg, decode_png16
from pickassist.world_core.render_pool import RenderPool
from pickassist.world_core.scene import WorldScene
from pickassist.world_core.sim import default_cameras


@pytest.fixture(scope="module")
def pool_and_scene():
    scene = WorldScene((0.14, 0.185), renderer="tiny")
    pool = RenderPool((0.14, 0.185), default_cameras(), renderer="tiny", timeout_s=20.0)
    yield pool, scene
    pool.close()
    scene.close()


def wait_frame(pool, name, limit_s=20.0):
    t = time.monotonic()
    while (frame := pool.poll(name, 0.05)) is None:
        assert time.monotonic() - t < limit_s, f"no {name} frame"
    return frame


def test_a_camera_renders_alone_while_the_other_is_idle(pool_and_scene):
    pool, scene = pool_and_scene
    pool.submit("hand", scene.snapshot())
    assert pool.busy("hand") and not pool.busy("scene")
    assert pool.poll("scene") is None  # nothing asked of it
    with pytest.raises(RuntimeError, match="hand is still busy"):
        pool.submit("hand", scene.snapshot())
    jpeg, png = wait_frame(pool, "hand")
    assert not pool.busy("hand")
    assert decode_jpeg(jpeg).shape == (240, 320, 3) and decode_png16(png).max() > 0
    # the same scene state renders the same image whichever way it is asked for
    both = pool.render(scene.snapshot())
    assert set(both) == {"hand", "scene"} and both["hand"][1] == png


def test_a_dead_worker_is_reported_by_its_camera(pool_and_scene):
    pool, scene = pool_and_scene
    pool.submit("scene", scene.snapshot())
    pool._procs["scene"].kill()  # this pool's own child, by its handle
    pool._procs["scene"].join(5.0)
    with pytest.raises(RuntimeError, match="render worker scene"):
        wait_frame(pool, "scene")
