"""Render the cameras in parallel worker processes (one per camera).

pybullet renders one image at a time per client; TinyRenderer uses one core.  On a
2-core machine two worker processes, each with its own copy of the scene posed from a
:meth:`~pickassist.world_core.scene.WorldScene.snapshot` of the world, render the two
cameras at the same time and encode their JPEG / 16-bit PNG payloads, so the world's loop
only steps the simulation and publishes.  Workers are started with the ``spawn`` method
(no inherited Zenoh session or pybullet client) before the service opens its session.
"""

from __future__ import annotations

import multiprocessing as mp
import time

from pickassist.world_core.camera import Camera

__all__ = ["RenderPool", "RenderWorkerError"]


class RenderWorkerError(RuntimeError):
    """A render worker has died or holds a frame over its time-out."""


def _worker(conn, obstacle_size, camera: Camera, renderer: str, jpeg_quality: int) -> None:
    from pickassist.bus.images import depth_to_mm, encode_jpeg, encode_png16
    from pickassist.world_core.scene import WorldScene

    scene = WorldScene(obstacle_size, renderer=renderer)
    try:
        while True:
            snap = conn.recv()
            if snap is None:
                break
            scene.apply_snapshot(snap)
            frame = camera.render(scene.cid, renderer=scene.renderer)
            conn.send((encode_jpeg(frame["rgb"], quality=jpeg_quality),
                       encode_png16(depth_to_mm(frame["depth"]))))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        scene.close()
        conn.close()


class RenderPool:
    """One render process per camera.

    Parameters
    ----------
    obstacle_size : (width, height)
        The scenario's box (the workers build the same scene).
    cameras : dict of str to Camera
    renderer : {"auto", "egl", "tiny"}
    """

    def __init__(self, obstacle_size, cameras: dict, renderer: str = "tiny", jpeg_quality: int = 85,
                 timeout_s: float = 5.0):
        ctx = mp.get_context("spawn")
        self.cameras = cameras
        self.timeout_s = float(timeout_s)
        self._sent: dict[str, float] = {}  # camera -> when its pending snapshot was sent
        self._conns = {}
        self._procs = {}
        for name, cam in cameras.items():
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, tuple(obstacle_size), cam, renderer, jpeg_quality),
                            name=f"render-{name}", daemon=True)
            p.start()
            child.close()
            self._conns[name], self._procs[name] = parent, p

    def busy(self, name: str) -> bool:
        """Camera ``name``'s worker is rendering a snapshot it has not returned yet."""
        return name in self._sent

    def submit(self, name: str, snapshot: dict) -> None:
        """Start rendering camera ``name`` at the scene state ``snapshot`` (it must be idle)."""
        if name in self._sent:
            raise RuntimeError(f"render worker {name} is still busy")
        try:
            self._conns[name].send(snapshot)
        except OSError as e:  # (BrokenPipeError: it died while idle)
            raise RenderWorkerError(f"render worker {name} has died ({e or type(e).__name__})") from None
        self._sent[name] = time.monotonic()

    def poll(self, name: str, timeout_s: float = 0.0):
        """Camera ``name``'s encoded ``(jpeg, png16)`` if its frame is done, else None.

        Raises :class:`RenderWorkerError` when the worker has died or held a frame over
        ``self.timeout_s`` (so does :meth:`submit` to a worker that has died).
        """
        if name not in self._sent:
            return None
        conn = self._conns[name]
        try:
            if not conn.poll(timeout_s):
                if time.monotonic() - self._sent[name] > self.timeout_s:
                    raise RenderWorkerError(f"render worker {name} did not answer within {self.timeout_s} s")
                return None
            out = conn.recv()
        except (EOFError, OSError) as e:
            raise RenderWorkerError(f"render worker {name} has died ({e or type(e).__name__})") from None
        del self._sent[name]
        return out

    def render(self, snapshot: dict) -> dict:
        """Encoded (jpeg, png16) bytes per camera for the scene state ``snapshot`` (waits)."""
        for name in self._conns:
            self.submit(name, snapshot)
        out = {}
        for name in self._conns:
            while (frame := self.poll(name, 0.05)) is None:
                pass
            out[name] = frame
        return out

    def close(self) -> None:
        for conn in self._conns.values():
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for name, p in self._procs.items():
            p.join(5.0)
            if p.is_alive():
                p.terminate()  # this pool's own child, by its handle
                p.join(2.0)
            self._conns[name].close()
        self._procs.clear()
