"""The recorder under the load the issue names: 2 robots x 3 cameras 640x480 JPEG @ 30 fps plus
the control streams of both robots at 50 Hz.

1. Throughput: 20 s of that data written through the Recorder (fed as fast as Python can, so
   this is the recorder's ceiling) next to a raw mcap Writer given the same pre-encoded
   payloads in the same run (ratio).
2. Control-loop jitter: a 50 Hz loop that records its command and mask every tick (as the
   console does) while camera frames arrive from another thread, recording on vs off.
"""

from __future__ import annotations

import itertools
import statistics
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
from mcap.writer import CompressionType, Writer

from benchmarks.latency import pct
from datastore import channels as ch
from datastore.recorder import EpisodeMeta, Recorder
from server.protocol import messages as m

SECONDS = 20.0
CAMERAS = [
    ("A", "left_wrist"),
    ("A", "right_wrist"),
    ("A", "top"),
    ("B", "left_wrist"),
    ("B", "right_wrist"),
    ("B", "top"),
]
FPS = 30.0
CONTROL_HZ = 50.0
JITTER_SECONDS = 8.0


def test_jpegs(count: int = 16) -> list[bytes]:
    """640x480 frames with the detail of a real scene (~50 kB at quality 80), each
    different (identical frames would let the chunk compressor cheat)."""
    return [test_jpeg(seed) for seed in range(count)]


def test_jpeg(seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:480, 0:640]
    image = np.stack([(x * 0.4) % 255, (y * 0.5) % 255, ((x + y) * 0.3) % 255], axis=-1)
    image += rng.normal(0, 12, image.shape)
    ok, data = cv2.imencode(".jpg", np.clip(image, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return data.tobytes()


def control_messages(robot: str, seq: int, stamp: int) -> list[tuple[str, object]]:
    header = m.Header(stamp_ns=stamp, seq=seq, robot=robot)
    zeros = [0.0] * 17
    return [
        (ch.STATE.key(robot), m.RobotState(header=header, position=zeros, velocity=zeros, holding=False)),
        (ch.TORQUES.key(robot), m.ArmTorques(header=header, torques=[0.0] * 12)),
        (ch.EXECUTED.key(robot), m.ExecutedCommand(header=header, action=zeros, command_seq=seq, holding=False)),
        (ch.COMMAND.key(robot), m.RobotCommand(header=header, action=zeros)),
        (ch.MASK.key(robot), m.InterventionMask(header=header, mask=[True] * 17)),
    ]


def workload(jpegs: list[bytes]) -> list[tuple[int, str, object]]:
    """(time offset ns, topic, message) for SECONDS of data, in time order."""
    items: list[tuple[int, str, object]] = []
    base = time.time_ns()
    for tick in range(int(SECONDS * CONTROL_HZ)):
        stamp = base + int(tick * 1e9 / CONTROL_HZ)
        for robot in "AB":
            items += [(stamp, topic, message) for topic, message in control_messages(robot, tick, stamp)]
    for n in range(int(SECONDS * FPS)):
        stamp = base + int(n * 1e9 / FPS)
        for c, (robot, camera) in enumerate(CAMERAS):
            frame = m.CameraFrame(
                header=m.Header(stamp_ns=stamp, seq=n, robot=robot),
                camera=camera,
                encoding="jpeg",
                width=640,
                height=480,
                data=jpegs[(n * len(CAMERAS) + c) % len(jpegs)],
            )
            items.append((stamp, ch.CAMERA.key(robot, camera), frame))
    items.sort(key=lambda item: item[0])
    return items


def raw_write_s(items: list[tuple[int, str, object]], path: Path) -> float:
    """The same payloads, encoded beforehand, through a bare mcap Writer: the floor."""
    encoded = [
        (stamp, topic, ch.encode_image(msg) if isinstance(msg, m.CameraFrame) else ch.encode_json(msg))  # type: ignore[arg-type]
        for stamp, topic, msg in items
    ]
    start = time.perf_counter()
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.LZ4)
        writer.start()
        schema = writer.register_schema("raw", "jsonschema", b"{}")
        channels: dict[str, int] = {}
        for stamp, topic, data in encoded:
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, "json", schema)
            writer.add_message(channels[topic], stamp, data, stamp)
        writer.finish()
    return time.perf_counter() - start


def recorder_write_s(items: list[tuple[int, str, object]], root: Path) -> tuple[float, int, int]:
    """Through the Recorder (encoding on its thread), until the episode file is finished."""
    recorder = Recorder(root)
    try:
        recorder.start_episode(EpisodeMeta(stage="stage1", task="painting"))
        start = time.perf_counter()
        for stamp, topic, message in items:
            if isinstance(message, m.CameraFrame):
                recorder.record_frame(topic, message, stamp)
                time.sleep(0)  # let the writer thread run, as bus callbacks would
            else:
                recorder.record(topic, message, stamp)  # type: ignore[arg-type]
        result = recorder.stop_episode("success")
        elapsed = time.perf_counter() - start
    finally:
        recorder.close()
    return elapsed, result.frames_dropped, result.path.stat().st_size


def control_jitter_ms(recorder: Recorder | None, jpegs: list[bytes]) -> list[float]:
    """Tick-to-tick deviation from 20 ms of a 50 Hz loop recording its commands, while six
    30 fps camera streams arrive from another thread."""
    stop = threading.Event()

    def cameras() -> None:
        n = 0
        period = 1.0 / FPS
        next_t = time.monotonic()
        while not stop.is_set():
            for c, (robot, camera) in enumerate(CAMERAS):
                frame = m.CameraFrame(
                    header=m.Header(stamp_ns=time.time_ns(), seq=n, robot=robot),
                    camera=camera,
                    encoding="jpeg",
                    width=640,
                    height=480,
                    data=jpegs[(n * len(CAMERAS) + c) % len(jpegs)],
                )
                if recorder is not None:
                    recorder.record_frame(ch.CAMERA.key(robot, camera), frame)
            n += 1
            next_t += period
            stop.wait(max(0.0, next_t - time.monotonic()))

    feeder = threading.Thread(target=cameras, daemon=True)
    feeder.start()
    period = 1.0 / CONTROL_HZ
    ticks: list[float] = []
    next_t = time.monotonic()
    tick = 0
    end = next_t + JITTER_SECONDS
    while next_t < end:
        ticks.append(time.monotonic())
        for robot in "AB":
            for topic, message in control_messages(robot, tick, time.time_ns()):
                if recorder is not None:
                    recorder.record(topic, message)  # type: ignore[arg-type]
        tick += 1
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    stop.set()
    feeder.join()
    return [abs((b - a) - period) * 1e3 for a, b in itertools.pairwise(ticks)]


def run() -> dict[str, float]:
    jpegs = test_jpegs()
    items = workload(jpegs)
    data_mb = sum(len(msg.data) for _, _, msg in items if isinstance(msg, m.CameraFrame)) / 1e6
    with tempfile.TemporaryDirectory() as tmp:
        raw_s = raw_write_s(items, Path(tmp) / "raw.mcap")
        rec_s, dropped, size = recorder_write_s(items, Path(tmp) / "rec")
        off = control_jitter_ms(None, jpegs)
        recorder = Recorder(Path(tmp) / "jitter")
        try:
            recorder.start_episode(EpisodeMeta(stage="stage1", task="painting"))
            on = control_jitter_ms(recorder, jpegs)
            jitter_result = recorder.stop_episode("success")
        finally:
            recorder.close()
    frames = int(SECONDS * FPS) * len(CAMERAS)
    jpeg_kb = statistics.mean(map(len, jpegs)) / 1e3
    print(
        f"\nRecording ({SECONDS:.0f} s of 2 robots x 3 cameras 640x480 JPEG ({jpeg_kb:.0f} kB) @ {FPS:.0f} fps"
        f" + 10 control streams @ {CONTROL_HZ:.0f} Hz; {data_mb:.0f} MB of frames)"
    )
    print(f"  raw mcap Writer, payloads pre-encoded      {raw_s:7.2f} s  ({SECONDS / raw_s:5.1f}x real time)")
    print(
        f"  Recorder (encoding + queue + thread)       {rec_s:7.2f} s  ({SECONDS / rec_s:5.1f}x real time), "
        f"ratio {rec_s / raw_s:.2f}x, {dropped} of {frames} frames dropped when fed flat out, file {size / 1e6:.0f} MB"
    )
    print(
        f"  50 Hz loop jitter, recording off: median {statistics.median(off):.3f} ms, p99 {pct(off, 99):.3f} ms;"
        f" on: median {statistics.median(on):.3f} ms, p99 {pct(on, 99):.3f} ms"
        f" ({jitter_result.frames_dropped} frames dropped at 30 fps x 6)"
    )
    return {"raw_s": raw_s, "recorder_s": rec_s, "ratio": rec_s / raw_s, "jitter_on_p99_ms": pct(on, 99)}


if __name__ == "__main__":
    run()
