"""The recorder and the `data` commands on their own: drops, a full disk, bad files."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import DatasetError, check_file, read_info
from datastore.layout import DatasetLayout
from datastore.mcap_file import RecordingError
from datastore.recorder import FLUSH_S, FRAME_QUEUE, EpisodeMeta, Recorder
from harness.processes import read_log, spawn_cli
from server.protocol import messages as m


def header(robot: str, seq: int) -> m.Header:
    return m.Header(stamp_ns=time.time_ns(), seq=seq, robot=robot)


def state(seq: int) -> m.RobotState:
    return m.RobotState(header=header("A", seq), position=[0.0] * 17, velocity=[0.0] * 17, holding=False)


def frame(seq: int, size: int = 1000) -> m.CameraFrame:
    """A stand-in JPEG: random bytes, which (like JPEG) do not compress."""
    return m.CameraFrame(
        header=header("env", seq), camera="top", encoding="jpeg", width=4, height=4, data=b"\xff\xd8" + os.urandom(size)
    )


def record_episode(recorder: Recorder, stage: str = "stage1", states: int = 50, outcome: str = "success") -> Path:
    recorder.start_episode(EpisodeMeta(stage=stage, task="painting", teleoperated="A", operator="Ada"))
    for seq in range(states):
        recorder.record(ch.STATE.key("A"), state(seq))
    return recorder.stop_episode(outcome).path


class SlowDisk:
    """A file whose writes wait while `gate` is closed: a disk that stalls."""

    def __init__(self, path: Path, mode: str, gate: threading.Event) -> None:
        self._file = open(path, mode)  # noqa: SIM115  closed by close()
        self._gate = gate

    def write(self, data: bytes) -> int:
        self._gate.wait()
        return self._file.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)


@pytest.mark.realtime  # real-time processes or timing bounds: run alone
def test_frames_beyond_the_queue_are_dropped_counted_and_marked_while_control_is_kept(tmp_path: Path) -> None:
    gate = threading.Event()
    gate.set()
    recorder = Recorder(tmp_path, opener=lambda path, mode: SlowDisk(path, mode, gate))
    try:
        recorder.start_episode(EpisodeMeta(stage="stage2", task="painting"))
        gate.clear()  # the disk stalls: the recorder's thread blocks in its next timed flush
        recorder.record(ch.STATE.key("A"), state(0))
        time.sleep(3 * FLUSH_S)
        for seq in range(1, 5 * FRAME_QUEUE + 1):
            recorder.record_frame(ch.CAMERA.key("env", "top"), frame(seq))
            recorder.record(ch.STATE.key("A"), state(seq))
        gate.set()
        result = recorder.stop_episode("success")
    finally:
        gate.set()
        recorder.close()
    counts: dict[str, int] = {}
    dropped_events = 0
    with open(result.path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == ch.EVENTS.key():
                event = json.loads(message.data)
                if event["kind"] == "frames_dropped":
                    dropped_events += int(event["detail"]["count"])
    assert counts[ch.STATE.key("A")] == 5 * FRAME_QUEUE + 1, "control data is never dropped"
    assert counts["/robot/env/camera/top"] == FRAME_QUEUE, "the queue's worth of frames is kept"
    assert result.frames_dropped == 4 * FRAME_QUEUE
    assert dropped_events == result.frames_dropped, "every dropped frame is in a gap event"
    assert read_info(result.path).end["frames_dropped"] == str(result.frames_dropped)


@pytest.mark.realtime  # real-time processes or timing bounds: run alone
def test_starting_the_next_episode_is_fast_and_numbering_continues(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path)
    try:
        record_episode(recorder)
        starts = []
        for _ in range(5):
            started = time.perf_counter()
            recorder.start_episode(EpisodeMeta(stage="stage1", task="painting"))
            starts.append(time.perf_counter() - started)
            recorder.stop_episode("success")
        print(f"start_episode: median {sorted(starts)[2] * 1e3:.1f} ms, max {max(starts) * 1e3:.1f} ms")
        assert max(starts) < 0.1
        with pytest.raises(ValueError, match="unknown stage"):
            EpisodeMeta(stage="stage9", task="painting")
        with pytest.raises(RecordingError, match="no episode is recording"):
            recorder.stop_episode("success")
    finally:
        recorder.close()
    assert [p.name for p in DatasetLayout(tmp_path).episode_files()][-1] == "episode_000006.mcap"
    reopened = Recorder(tmp_path)
    try:
        assert record_episode(reopened).name == "episode_000007.mcap"
    finally:
        reopened.close()


@pytest.mark.realtime  # real-time processes or timing bounds: run alone
def test_two_consoles_record_into_one_dataset_and_neither_takes_the_others_open_files(tmp_path: Path) -> None:
    """A second recorder on a dataset where the first is recording leaves the first's open episode
    and session log alone (they are locked while written), numbers its own episode past them, and
    both finish complete files; a third, started after both closed, finds nothing to recover."""
    first = Recorder(tmp_path)
    try:
        first.start_episode(EpisodeMeta(stage="stage1", task="painting", teleoperated="A"))
        first.record(ch.STATE.key("A"), state(0))
        open_files = set(DatasetLayout(tmp_path).partial_files())
        second = Recorder(tmp_path)
        try:
            assert second.recovered == [] and open_files <= set(DatasetLayout(tmp_path).partial_files())
            assert record_episode(second).name == "episode_000002.mcap"
        finally:
            second.close()
        assert first.stop_episode("success").path.name == "episode_000001.mcap"
    finally:
        first.close()
    third = Recorder(tmp_path)
    third.close()
    assert third.recovered == []
    for path in DatasetLayout(tmp_path).episode_files():
        check_file(path)
        assert read_info(path).index == int(path.stem.split("_")[1])


WRITER = """
import sys, time
from datastore import channels as ch
from datastore.recorder import EpisodeMeta, Recorder
from tests.test_datastore import state
recorder = Recorder(sys.argv[1])
for n in range(int(sys.argv[2])):
    recorder.start_episode(EpisodeMeta(stage="eval", task="painting", notes=sys.argv[3]))
    for seq in range(20):
        recorder.record(ch.STATE.key("A"), state(seq))
    if sys.argv[4] == "hang":  # killed here, mid-episode: its start is on disk (start_episode waits for it)
        print("recording", flush=True)
        time.sleep(60)
    recorder.stop_episode("success")
recorder.close()
"""


@pytest.mark.realtime  # real-time processes or timing bounds: run alone
def test_consoles_starting_episodes_at_once_never_share_a_number_and_a_dead_ones_episode_is_recovered(
    tmp_path: Path,
) -> None:
    """Four processes record 5 episodes each into one dataset at the same time: 20 complete files
    with 20 distinct numbers, each file's own index its name's. A process killed mid-episode
    leaves a .partial file that the next recorder rebuilds (its lock died with it), while a
    living one's stays untouched, and `data recover` refuses to take it."""
    import signal
    import sys

    root = Path(__file__).resolve().parents[1]

    def writer(count: int, tag: str, mode: str) -> subprocess.Popen[str]:
        argv = [sys.executable, "-c", WRITER, str(tmp_path), str(count), tag, mode]
        return subprocess.Popen(argv, cwd=root, stdout=subprocess.PIPE, text=True)

    writers = [writer(5, f"writer-{n}", "finish") for n in range(4)]
    assert [w.wait(timeout=120) for w in writers] == [0, 0, 0, 0]
    files = DatasetLayout(tmp_path).episode_files()
    assert [int(p.stem.split("_")[1]) for p in files] == list(range(1, 21))
    infos = [read_info(p) for p in files]
    assert [i.index for i in infos] == list(range(1, 21))
    assert sorted(i.meta["notes"] for i in infos) == sorted(f"writer-{n}" for n in range(4) for _ in range(5))

    dead, living = writer(1, "killed", "hang"), writer(1, "living", "hang")
    try:
        for process in (dead, living):
            assert process.stdout is not None and process.stdout.readline() == "recording\n"
        dead.send_signal(signal.SIGKILL)
        dead.wait(timeout=10)
        recorder = Recorder(tmp_path)
        recorder.close()
        (recovered,) = [r.path for r in recorder.recovered if r.path.parent.name == "episodes"]
        assert (read_info(recovered).meta["notes"], read_info(recovered).outcome) == ("killed", "interrupted")
        assert [r.path.parent.name for r in recorder.recovered] == ["episodes", "sessions"]  # the dead one's
        (open_episode,) = [p for p in DatasetLayout(tmp_path).partial_files() if p.parent.name == "episodes"]
        assert open_episode.name != recovered.name + ".partial"  # the living writer's, untouched
        assert living.poll() is None
        refused = subprocess.run(
            [sys.executable, "-m", "server.cli", "data", "recover", str(open_episode)],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert refused.returncode != 0 and "is being recorded by a running console" in refused.stderr
        assert open_episode.exists()
    finally:
        living.kill()
        living.wait(timeout=10)


class FillingDisk:
    """A file that takes `room` bytes and then fails like a full disk (ENOSPC)."""

    def __init__(self, path: Path, mode: str, room: list[int]) -> None:
        self._file = open(path, mode)  # noqa: SIM115  closed by close()
        self._room = room

    def write(self, data: bytes) -> int:
        if len(data) > self._room[0]:
            raise OSError(errno.ENOSPC, "No space left on device")
        self._room[0] -= len(data)
        return self._file.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)


def tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    if shutil.which("mount") is None:
        return False
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return done.returncode == 0


@pytest.fixture(params=["tmpfs", "injected"])
def small_disk(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Path, Any]]:
    """A dataset directory with room for about 600 kB: a real tmpfs where mounting is allowed,
    otherwise files that fail with ENOSPC once 600 kB are written."""
    root = tmp_path / "disk"
    if request.param == "tmpfs":
        if not tmpfs(root, "640k"):
            pytest.skip("mounting a tmpfs is not allowed here (the injected variant covers the disk-full path)")
        try:
            yield root, open
        finally:
            subprocess.run(["umount", str(root)], check=False)
    else:
        root.mkdir()
        room = [600_000]
        yield root, lambda path, mode: FillingDisk(path, mode, room)


@pytest.mark.realtime  # real-time processes or timing bounds: run alone
def test_a_full_disk_ends_the_episode_clearly_and_keeps_earlier_ones(small_disk: tuple[Path, Any]) -> None:
    root, opener = small_disk
    recorder = Recorder(root, opener=opener)
    try:
        first = record_episode(recorder)
        recorder.start_episode(EpisodeMeta(stage="stage1", task="painting"))
        for seq in range(400):  # 40 MB of frames into a 600 kB disk, at a camera's pace
            recorder.record_frame(ch.CAMERA.key("env", "top"), frame(seq, size=100_000))
            recorder.record(ch.STATE.key("A"), state(seq))
            time.sleep(0.002)
            if recorder.episode_index is None:
                break
        assert recorder.episode_index is None, "the episode ends when the disk is full"
        assert "disk full" in recorder.error and "episode 2 stopped" in recorder.error
        with pytest.raises(RecordingError, match=r"no episode is recording.*disk full"):
            recorder.stop_episode("success")
    finally:
        recorder.close()
    assert check_file(first) == [], "the earlier episode is intact"
    assert DatasetLayout(root).episode_path(2).with_suffix(".mcap.partial").exists(), "left for recovery"


@pytest.mark.realtime  # real-time processes or timing bounds: run alone
def test_a_start_refused_by_a_full_disk_leaves_nothing_and_the_next_start_takes_its_number(tmp_path: Path) -> None:
    room = [0]

    def opener(path: Path, mode: str) -> Any:  # the disk is full for episodes (the session log has room)
        return FillingDisk(path, mode, room) if "episodes" in path.parts else open(path, mode)

    recorder = Recorder(tmp_path / "set", opener=opener)
    try:
        for attempt in range(3):
            room[0] = 40 * attempt  # no room, then a few bytes: each start fails at a later write
            with pytest.raises(RecordingError, match="disk full"):
                recorder.start_episode(EpisodeMeta(stage="stage1", task="painting"))
            assert list((tmp_path / "set" / "episodes").iterdir()) == [], "a failed start left debris"
        room[0] = 10**9
        assert recorder.start_episode(EpisodeMeta(stage="stage1", task="painting")) == 1
        recorder.record(ch.STATE.key("A"), state(0))
        done = recorder.stop_episode("success")
    finally:
        recorder.close()
    assert done.index == 1 and check_file(done.path) == []
    assert [p.name for p in (tmp_path / "set" / "episodes").iterdir()] == ["episode_000001.mcap"]


def run_data(*args: str, tmp_path: Path) -> tuple[int, str]:
    log_path = str(tmp_path / f"data-{time.monotonic_ns()}.log")
    process = spawn_cli(["data", *args], log_path)
    return process.wait(timeout=60), read_log(log_path)


def test_a_file_cut_anywhere_is_reported_as_a_problem_never_raised(tmp_path: Path) -> None:
    """Cut at every byte: `read_info` says DatasetError and `check_file` lists a problem. (Cut
    inside a record's length field, the mcap library raises struct.error: CI once hit it.)"""
    recorder = Recorder(tmp_path / "set")
    try:
        episode = record_episode(recorder, states=20)
    finally:
        recorder.close()
    data = episode.read_bytes()
    for cut in range(len(data)):
        episode.write_bytes(data[:cut])
        assert check_file(episode), f"a file cut at byte {cut} of {len(data)} passed the check"
        with pytest.raises(DatasetError):
            read_info(episode)


def test_data_ls_info_and_check_on_a_dataset(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path / "set")
    try:
        record_episode(recorder, "stage1")
        second = record_episode(recorder, "stage2", outcome="failure")
        record_episode(recorder, "stage3")
    finally:
        recorder.close()
    rc, out = run_data("ls", str(tmp_path / "set"), tmp_path=tmp_path)
    assert rc == 0 and "3 episodes" in out and "stage2" in out and "failure" in out
    rc, out = run_data("ls", str(tmp_path / "set"), "--stage", "stage3", tmp_path=tmp_path)
    assert rc == 0 and "1 episodes" in out
    rc, out = run_data("info", str(second), tmp_path=tmp_path)
    assert rc == 0 and "failure" in out and "/robot/A/state" in out and "Ada" in out
    rc, out = run_data("check", str(tmp_path / "set"), tmp_path=tmp_path)
    assert rc == 0 and out.count("ok  ") == 3

    # A damaged file: check says which and exits 1; info says it plainly, without a traceback.
    data = second.read_bytes()
    second.write_bytes(data[: len(data) // 2])
    rc, out = run_data("check", str(tmp_path / "set"), tmp_path=tmp_path)
    assert rc == 1 and str(second) in out and "Traceback" not in out
    rc, out = run_data("info", str(tmp_path / "missing.mcap"), tmp_path=tmp_path)
    assert rc == 1 and "no such episode file" in out and "Traceback" not in out
    rc, out = run_data("ls", str(tmp_path / "nowhere"), tmp_path=tmp_path)
    assert rc == 1 and "not a dataset directory" in out and "Traceback" not in out
    # The damaged episode can be rebuilt from what is left of it: here the cut took only the
    # summary, so its end record (outcome "failure") survives and is kept.
    rc, out = run_data("recover", str(second), "--out", str(tmp_path / "rebuilt.mcap"), tmp_path=tmp_path)
    assert rc == 0, out
    rebuilt = read_info(tmp_path / "rebuilt.mcap")
    assert (rebuilt.stage, rebuilt.outcome) == ("stage2", "failure")
    assert check_file(tmp_path / "rebuilt.mcap") == []
