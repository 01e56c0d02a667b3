"""Seeking in a 10 minute recording, as the review app does on every scrub.

A synthetic 10 minute episode (both robots' state, executed actions and masks at 50 Hz, the
environment state at 50 Hz, the top camera at 10 Hz, 320x240 JPEG) is written through the
Recorder. Opening it (plot arrays, events and the label proposals in one pass) is timed
against the two passes it replaced. Then random cursor times are looked up:
- index seek: EpisodeTimeline.seek (the MCAP chunk index, newest first from the cursor);
- the review app's whole cursor update (seek, 3D pose, plot, camera image), no browser;
- baseline in the same run: reading forward from the start of the file up to the cursor.
Medians and the ratio to the baseline are printed.
"""

from __future__ import annotations

import random
import socket
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader

from benchmarks.latency import pct
from datastore import channels as ch
from datastore.catalog import read_info
from datastore.recorder import EpisodeMeta, Recorder
from server.eval.proposals import ProposalBuilder, propose
from server.protocol import messages as m
from server.review.app import ReviewApp
from server.review.config import ReviewConfig
from server.review.timeline import EpisodeTimeline
from server.sim.backend import describe_world, env_state_of
from server.sim.scenes import build_scene
from server.sim.world import SimWorld

MINUTES = 10
TICK_NS = 20_000_000
FRAME_EVERY = 5  # ticks: 10 Hz
SEEKS = 40
BASELINE_SEEKS = 5


def write_episode(root: Path) -> Path:
    build = build_scene("painting")
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    recorder = Recorder(root, model=describe_world(world, "sim", {}, 0))
    t0 = time.time_ns()
    ticks = MINUTES * 60 * 50
    rng = np.random.default_rng(0)
    jpegs = []
    for k in range(16):
        noise = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) // 4 + k * 10
        jpegs.append(cv2.imencode(".jpg", noise, [cv2.IMWRITE_JPEG_QUALITY, 70])[1].tobytes())
    try:
        recorder.start_episode(EpisodeMeta(stage="eval", task="painting"))
        env = env_state_of(world, t0, 0)
        for i in range(ticks):
            stamp = t0 + i * TICK_NS
            for robot in "AB":
                position, velocity = world.robot_state(robot)
                header = m.Header(stamp_ns=stamp, seq=i, robot=robot)
                recorder.record(
                    ch.STATE.key(robot),
                    m.RobotState(header=header, position=position.tolist(), velocity=velocity.tolist(), holding=False),
                    stamp,
                )
                action = position.copy()
                action[:3] = 0.0
                executed = m.ExecutedCommand(header=header, action=action.tolist(), command_seq=i, holding=False)
                recorder.record(ch.EXECUTED.key(robot), executed, stamp)
                recorder.record(ch.MASK.key(robot), m.InterventionMask(header=header, mask=[False] * 17), stamp)
            env.header = m.Header(stamp_ns=stamp, seq=i, robot=m.ENV_ID)
            recorder.record(ch.ENV_STATE.key(), env, stamp)
            if i % FRAME_EVERY == 0:
                header = m.Header(stamp_ns=stamp, seq=i, robot="env")
                frame = m.CameraFrame(
                    header=header, camera="top", encoding="jpeg", width=320, height=240, data=jpegs[i % 16]
                )
                recorder.record_frame(ch.CAMERA.key("env", "top"), frame, stamp)
                time.sleep(0.0015)  # within the recorder's frame queue: nothing dropped
        return recorder.stop_episode("success").path
    finally:
        recorder.close()


def scan_to(path: Path, t_ns: int) -> int:
    """Baseline: read forward from the start until the cursor, keeping the latest of each stream."""
    latest: dict[str, bytes] = {}
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(ending_at=t_ns):
            latest[channel.topic] = message.data
    return len(latest)


def run() -> None:
    print(f"review seek benchmark: writing a {MINUTES} minute episode ...", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        path = write_episode(Path(tmp))
        print(f"  wrote {path.stat().st_size / 1e6:.0f} MB in {time.perf_counter() - started:.0f} s")
        started = time.perf_counter()
        info = read_info(path)
        timeline = EpisodeTimeline(path, info, listeners=[ProposalBuilder(info)])
        one_pass_s = time.perf_counter() - started
        print(f"  opening it with its label proposals, one pass: {one_pass_s:.2f} s")
        started = time.perf_counter()
        EpisodeTimeline(path).close()
        propose(path)
        two_pass_s = time.perf_counter() - started
        print(
            f"  baseline, timeline then proposals (two passes): {two_pass_s:.2f} s "
            f"(ratio {one_pass_s / two_pass_s:.2f})"
        )
        rng = random.Random(1)
        times = [rng.uniform(0.0, timeline.duration_s) for _ in range(SEEKS)]
        seek_ms = []
        for t in times:
            started = time.perf_counter()
            moment = timeline.seek(t)
            seek_ms.append((time.perf_counter() - started) * 1e3)
            assert moment.frames and moment.states and moment.env is not None
        timeline.close()
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        app = ReviewApp(ReviewConfig(dataset=Path(tmp), port=port))
        try:
            show_ms = []
            for t in times:
                started = time.perf_counter()
                app.show(t)
                show_ms.append((time.perf_counter() - started) * 1e3)
        finally:
            app.close()
        scan_ms = []
        for t in times[:BASELINE_SEEKS]:
            started = time.perf_counter()
            scan_to(path, timeline.start_ns + int(t * 1e9))
            scan_ms.append((time.perf_counter() - started) * 1e3)
    seek, show, scan = statistics.median(seek_ms), statistics.median(show_ms), statistics.median(scan_ms)
    print(f"  index seek:           median {seek:7.1f} ms, p95 {pct(seek_ms, 95):7.1f} ms ({SEEKS} random times)")
    print(f"  whole cursor update:  median {show:7.1f} ms, p95 {pct(show_ms, 95):7.1f} ms (seek + 3D + plot + image)")
    print(f"  baseline (scan):      median {scan:7.1f} ms ({BASELINE_SEEKS} times)")
    print(f"  ratio seek / scan: {seek / scan:.4f} ({scan / seek:.0f}x faster)")


if __name__ == "__main__":
    run()
