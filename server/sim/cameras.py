"""Offscreen camera rendering and JPEG encoding on a thread of its own.

The physics thread hands over a snapshot (qpos + time) through a one-slot mailbox and never
waits: if the renderer is still busy with the previous snapshot, the older one is dropped and
counted (camera frames are previews; DESIGN.md principle 4).

Making a GL context and MuJoCo's render context, and the first render of each camera (shader
compilation), hold the interpreter for 100+ ms here, and far longer on a machine whose disk
cache is cold: done on the first frame, that stalled the control loop of a backend whose robots
were already on the bus (a conformance test saw 35 of 50 states in a second). `start()` does it
all before it returns, so the backend declares its robots only once rendering is warm.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

log = logging.getLogger("sai.sim.cameras")


@dataclass(frozen=True)
class CameraStream:
    owner: str  # robot id, or "env" for shared cameras
    name: str  # bus camera name, e.g. "top", "left_wrist"
    mjcf_camera: str
    width: int
    height: int
    every_n_ticks: int  # render on ticks where tick % every_n_ticks == 0
    partner_mask: bool = False  # also publish a PNG mask of the Stage-1 partner's pixels


@dataclass(frozen=True)
class Snapshot:
    tick: int
    stamp_ns: int
    qpos: np.ndarray
    streams: tuple[CameraStream, ...]


@dataclass(frozen=True)
class EncodedFrame:
    stream: CameraStream
    stamp_ns: int
    encoding: str
    width: int
    height: int
    data: bytes
    mask: bool


class CameraWorker:
    def __init__(
        self,
        model: mujoco.MjModel,
        publish: Callable[[EncodedFrame], None],
        partner_geoms: frozenset[int] = frozenset(),
        jpeg_quality: int = 80,
    ) -> None:
        self._model = model
        self._publish = publish
        self._partner_geoms = np.array(sorted(partner_geoms), dtype=np.int32)
        self._quality = jpeg_quality
        self._slot: Snapshot | None = None
        self._cond = threading.Condition()
        self._stop = False
        self._busy = False
        self.dropped = 0
        self.rendered = 0
        self.failed = 0
        self.error: str | None = None  # set when rendering cannot work at all (no GL context)
        self._thread = threading.Thread(target=self._run, name="camera-render", daemon=True)
        self._ready = threading.Event()
        self._warm_up: tuple[CameraStream, ...] = ()
        self.warmed = 0  # streams rendered once by start(), before the control loop

    def start(self, streams: tuple[CameraStream, ...] = (), timeout_s: float = 60.0) -> None:
        """Start the render thread and wait until it has a renderer for every stream's size and
        has rendered each stream once (or has failed: `error` then says why)."""
        self._warm_up = streams
        self._thread.start()
        if streams and not self._ready.wait(timeout_s):
            log.warning("camera warm-up still running after %.0f s; the control loop starts anyway", timeout_s)

    def submit(self, snapshot: Snapshot) -> None:
        """Never blocks. A snapshot not yet picked up is replaced (and counted as dropped)."""
        if self.error is not None:
            return
        with self._cond:
            if self._slot is not None:
                self.dropped += len(self._slot.streams)
            self._slot = snapshot
            self._cond.notify_all()

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Block until every submitted snapshot is rendered (lockstep: frames never drop)."""
        with self._cond:
            return self._cond.wait_for(
                lambda: (self._slot is None and not self._busy) or self._stop or self.error is not None, timeout_s
            )

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        data = mujoco.MjData(self._model)
        renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        try:
            ok = self._prepare(renderers, data)
            self._ready.set()
            if not ok:
                return
            while True:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
                    while self._slot is None and not self._stop:
                        self._cond.wait()
                    if self._stop:
                        return
                    snapshot, self._slot = self._slot, None
                    self._busy = True
                assert snapshot is not None
                data.qpos[:] = snapshot.qpos
                mujoco.mj_kinematics(self._model, data)
                mujoco.mj_camlight(self._model, data)
                if self._model.nflex:
                    mujoco.mj_flex(self._model, data)
                for stream in snapshot.streams:
                    size = (stream.width, stream.height)
                    if size not in renderers and not self._add_renderer(renderers, size):
                        return
                    try:
                        self._render(renderers[size], data, stream, snapshot.stamp_ns)
                    except Exception:
                        self.failed += 1
                        log.exception("rendering %s/%s failed", stream.owner, stream.name)
        finally:
            for renderer in renderers.values():
                renderer.close()

    def _add_renderer(self, renderers: dict[tuple[int, int], mujoco.Renderer], size: tuple[int, int]) -> bool:
        try:
            renderers[size] = mujoco.Renderer(self._model, size[1], size[0])
            return True
        except Exception as error:  # no usable GL: cameras are off, control goes on
            self._fail(f"offscreen rendering unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {error}")
            return False

    def _prepare(self, renderers: dict[tuple[int, int], mujoco.Renderer], data: mujoco.MjData) -> bool:
        """Renderers for every stream's size and one render of each stream (nothing published)."""
        if not self._warm_up:
            return True
        mujoco.mj_forward(self._model, data)
        for stream in self._warm_up:
            size = (stream.width, stream.height)
            if size not in renderers and not self._add_renderer(renderers, size):
                return False
            renderer = renderers[size]
            try:
                renderer.update_scene(data, camera=stream.mjcf_camera)
                renderer.render()
                if stream.partner_mask and self._partner_geoms.size:
                    renderer.enable_segmentation_rendering()
                    renderer.update_scene(data, camera=stream.mjcf_camera)
                    renderer.render()
                    renderer.disable_segmentation_rendering()
                self.warmed += 1
            except Exception:
                log.exception("warming up %s/%s failed", stream.owner, stream.name)
        return True

    def _fail(self, reason: str) -> None:
        log.error("cameras disabled: %s", reason)
        with self._cond:
            self.error = reason
            self._slot = None
            self._cond.notify_all()

    def _render(self, renderer: mujoco.Renderer, data: mujoco.MjData, stream: CameraStream, stamp_ns: int) -> None:
        renderer.disable_segmentation_rendering()
        renderer.update_scene(data, camera=stream.mjcf_camera)
        rgb = renderer.render()
        ok, jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self._quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        self._publish(EncodedFrame(stream, stamp_ns, "jpeg", stream.width, stream.height, jpeg.tobytes(), False))
        self.rendered += 1
        if stream.partner_mask and self._partner_geoms.size:
            renderer.enable_segmentation_rendering()
            renderer.update_scene(data, camera=stream.mjcf_camera)
            seg = renderer.render()
            is_geom = seg[:, :, 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
            mask = (is_geom & np.isin(seg[:, :, 0], self._partner_geoms)).astype(np.uint8) * 255
            ok, png = cv2.imencode(".png", mask)
            if not ok:
                raise RuntimeError("PNG encoding failed")
            self._publish(EncodedFrame(stream, stamp_ns, "png", stream.width, stream.height, png.tobytes(), True))
