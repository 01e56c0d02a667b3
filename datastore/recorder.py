"""The recorder: a session log always, and one MCAP file per episode, written on its own thread.

Callers (the console's control loop and bus callbacks) only append to in-memory queues and
never wait on the disk. Control, command, mask, event and state messages are never dropped;
camera frames are dropped when more than FRAME_QUEUE are waiting, counted, and recorded as a
"frames_dropped" event in the episode. Files are flushed every FLUSH_S (a flush also closes
the MCAP chunk; an unflushed control-only chunk would lose everything), so a killed process
loses about that much: the documented bound is CRASH_LOSS_BOUND_S, kept with margin for the
writer's scheduling and a console tick (`python -m benchmarks crash` measures it over 20 kills).
A disk error ends the episode with a clear message; its .partial file stays for recovery.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import msgspec

from server.protocol import messages as m

from . import channels as ch
from .file_locks import abandoned
from .foxglove_scene import CLOTH_HZ, FoxgloveScene
from .layout import DatasetLayout
from .mcap_file import McapFile, RecordingError, claim_file
from .offline import METADATA_KEY, OfflineTracker
from .recover import RecoverReport, RecoveryError, recover_partial

log = logging.getLogger("sai.recorder")

FLUSH_S = 0.1
CRASH_LOSS_BOUND_S = 0.25  # what README and docs/datastore.md promise a SIGKILL loses at most
FRAME_QUEUE = 64  # camera frames waiting for the disk before new ones are dropped
CONTROL_QUEUE_LIMIT = 200_000  # ~10 minutes of control messages: past this the disk cannot keep up
ACK_TIMEOUT_S = 5.0


def software_version() -> str:
    try:
        return importlib_metadata.version("sai-console")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


@dataclass
class EpisodeMeta:
    """What an episode is: written as its "episode" metadata record when it starts."""

    stage: str
    task: str
    teleoperated: str = ""  # robot an operator teleoperates ("" for none, e.g. eval)
    operator: str = ""
    seed: int = 0
    policies: dict[str, dict[str, str]] = field(default_factory=dict)  # robot -> {checkpoint, sha256}
    variation: dict[str, dict[str, float]] = field(default_factory=dict)  # robot -> deployment variation
    backend: str = ""
    console: str = ""
    notes: str = ""

    def __post_init__(self) -> None:
        if self.stage not in ch.STAGES:
            raise ValueError(f"unknown stage {self.stage!r}; choose one of {', '.join(ch.STAGES)}")

    def record(self, index: int, started_ns: int) -> dict[str, str]:
        return {
            "index": str(index),
            "stage": self.stage,
            "task": self.task,
            "teleoperated": self.teleoperated,
            "operator": self.operator,
            "seed": str(self.seed),
            "policies": json.dumps(self.policies, sort_keys=True),
            "variation": json.dumps(self.variation, sort_keys=True),
            "backend": self.backend,
            "console": self.console,
            "notes": self.notes,
            "software_version": software_version(),
            "started_ns": str(started_ns),
        }


@dataclass(frozen=True)
class EpisodeResult:
    index: int
    path: Path
    outcome: str
    duration_s: float
    messages: int
    frames_dropped: int


@dataclass
class _Episode:
    index: int
    file: McapFile
    started_ns: int
    dropped: dict[str, list[int]] = field(default_factory=dict)  # topic -> [count, first_ns, last_ns]
    frames_dropped: int = 0
    offline: OfflineTracker = field(default_factory=OfflineTracker)  # robots off the bus, for the end record
    scene: FoxgloveScene | None = None  # the model's links and cloth for Foxglove, when the model is known
    cloth_ns: int = -(10**18)  # source stamp of the cloth last written
    scene_written: bool = False  # the geometry and the fixed scenery's frames, written once


class Recorder:
    def __init__(
        self,
        dataset: Path,
        session: dict[str, str] | None = None,
        model: m.DescriptionReply | None = None,
        opener: Any = open,
    ) -> None:
        self.layout = DatasetLayout(Path(dataset))
        try:
            self.layout.create()
        except OSError as error:
            raise RecordingError(f"cannot use {dataset} as a dataset directory: {error.strerror or error}") from None
        self.model = model
        self._scene: tuple[m.DescriptionReply, FoxgloveScene | None] | None = None
        self._opener = opener
        self.recovered: list[RecoverReport] = []
        for partial in self.layout.partial_files():
            with abandoned(partial) as left_by_a_crash:  # not those another console is writing
                if not left_by_a_crash:
                    continue
                try:
                    self.recovered.append(recover_partial(partial))
                    log.warning("recovered %s", self.recovered[-1].summary())
                except RecoveryError as error:
                    log.error("could not recover %s: %s", partial, error)
        self._next_index = 1
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._control: deque[tuple[Any, ...]] = deque()
        self._frames: deque[tuple[str, m.CameraFrame, int]] = deque()
        self._stop = False
        self._episode: _Episode | None = None
        self.episode_index: int | None = None  # the episode being recorded, as callers see it
        self.error = ""
        self.frames_dropped = 0
        self.overflowed = False
        started_ns = time.time_ns()
        self._session: McapFile | None = self._new_session_file(started_ns / 1e9)
        self._session.metadata(
            ch.SESSION_METADATA,
            {"pid": str(os.getpid()), "started_ns": str(started_ns), "software_version": software_version()}
            | (session or {}),
        )
        self._session.flush()
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ callers' side (never blocks on disk)
    def record(self, topic: str, message: msgspec.Struct, log_ns: int | None = None) -> None:
        """Into the open episode; never dropped. Ignored while no episode is open."""
        self._push(("episode", topic, message, log_ns or time.time_ns()))

    def record_event(self, event: m.Event, log_ns: int | None = None) -> None:
        """Into the session log and the open episode."""
        self._push(("event", ch.EVENTS.key(), event, log_ns or time.time_ns()))

    def log(self, topic: str, message: msgspec.Struct, log_ns: int | None = None) -> None:
        """Into the session log only (console and backend status)."""
        self._push(("session", topic, message, log_ns or time.time_ns()))

    def record_frame(self, topic: str, frame: m.CameraFrame, log_ns: int | None = None) -> None:
        """Into the open episode, unless FRAME_QUEUE frames already wait: then dropped and counted."""
        log_ns = log_ns or time.time_ns()
        with self._lock:
            if self.episode_index is None:
                return
            if len(self._frames) >= FRAME_QUEUE:
                self._control.append(("dropped", topic, frame, log_ns))
            else:
                self._frames.append((topic, frame, log_ns))
            self._wake.notify()

    def _push(self, item: tuple[Any, ...]) -> None:
        with self._lock:
            if len(self._control) >= CONTROL_QUEUE_LIMIT:
                self.overflowed = True  # the thread ends the episode with an error; see _run
            self._control.append(item)
            self._wake.notify()

    def start_episode(self, meta: EpisodeMeta) -> int:
        """Open the next episode file; returns its index. Raises RecordingError."""
        result = self._call("start", meta)
        assert isinstance(result, int)
        return result

    def stop_episode(self, outcome: str, notes: str = "") -> EpisodeResult:
        if outcome not in ch.OUTCOMES:
            raise ValueError(f"unknown outcome {outcome!r}; choose one of {', '.join(ch.OUTCOMES)}")
        result = self._call("stop", outcome, notes)
        assert isinstance(result, EpisodeResult)
        return result

    def _call(self, command: str, *args: Any) -> Any:
        done = threading.Event()
        reply: list[Any] = []
        self._push((command, args, done, reply))
        if not done.wait(ACK_TIMEOUT_S):
            raise RecordingError(f"the recorder did not answer {command} within {ACK_TIMEOUT_S:.0f} s")
        if isinstance(reply[0], Exception):
            raise reply[0]
        return reply[0]

    def close(self) -> None:
        """Finish the session log; an open episode ends as "aborted"."""
        with self._lock:
            self._stop = True
            self._wake.notify()
        self._thread.join(timeout=30.0)

    # ------------------------------------------------------------------ the writer thread
    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            with self._lock:
                if not self._control and not self._frames and not self._stop:
                    self._wake.wait(FLUSH_S / 2)
                control, self._control = self._control, deque()
                frames, self._frames = self._frames, deque()
                stopping = self._stop
                overflowed, self.overflowed = self.overflowed, False
            # Frames first: every frame taken here was queued while its episode was open, before
            # any stop in `control` (file order does not matter, MCAP readers order by log time).
            for topic, frame, log_ns in frames:
                self._write_episode(topic, frame, log_ns)
            for item in control:
                self._handle(item)
            if overflowed and self._episode is not None:
                self._fail(f"the disk could not keep up: over {CONTROL_QUEUE_LIMIT} messages waited")
            if time.monotonic() - last_flush >= FLUSH_S:
                self._flush()
                last_flush = time.monotonic()
            if stopping:
                if self._episode is not None:
                    self._stop_episode("aborted", "the console stopped during the episode")
                self._close_session()
                return

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind in ("start", "stop"):
            _, args, done, reply = item
            try:
                reply.append(self._start_episode(*args) if kind == "start" else self._stop_episode(*args))
            except (RecordingError, ValueError) as error:
                reply.append(error)
            done.set()
            return
        _, topic, message, log_ns = item
        if kind == "dropped":
            self._count_drop(topic, log_ns)
            return
        if kind in ("event", "session"):
            self._write_session(topic, message, log_ns)
        if kind in ("event", "episode"):
            self._write_episode(topic, message, log_ns)

    def _write_session(self, topic: str, message: msgspec.Struct, log_ns: int) -> None:
        if self._session is None:
            return
        try:
            self._session.write(topic, message, log_ns)
        except RecordingError as error:
            self._session_failed(error)

    def _write_episode(self, topic: str, message: msgspec.Struct, log_ns: int) -> None:
        episode = self._episode
        if episode is None:
            return
        try:
            self._report_drops(episode, topic)
            episode.file.write(topic, message, log_ns)
            if isinstance(message, m.Event):
                episode.offline.feed(message.kind, message.detail.get("robot", ""), log_ns)
            transforms = ch.transforms_of(message)
            if transforms is not None:
                stamp = message.header.stamp_ns  # type: ignore[attr-defined]  states and env states have one
                episode.file.write(ch.TF.key(), transforms, log_ns, stamp)
            if episode.scene is not None and isinstance(message, m.RobotState | m.EnvState):
                try:
                    self._write_scene(episode, episode.scene, message, log_ns)
                except RecordingError:
                    raise
                except Exception:  # derived for Foxglove: never worth the recording itself
                    log.exception("Foxglove links stop for episode %d", episode.index)
                    episode.scene = None
        except RecordingError as error:
            self._fail(str(error))

    def _write_scene(
        self, episode: _Episode, scene: FoxgloveScene, message: m.RobotState | m.EnvState, log_ns: int
    ) -> None:
        stamp = message.header.stamp_ns
        if not episode.scene_written:  # with the episode's first state: at its time, like the rest
            episode.file.write(ch.GEOMETRY.key(), scene.geometry(stamp), log_ns, stamp)
            episode.file.write(ch.LINKS.key(), scene.static_links(stamp), log_ns, stamp)
            episode.scene_written = True
        links = scene.links(message)
        if links is not None:
            episode.file.write(ch.LINKS.key(), links, log_ns, stamp)
        if isinstance(message, m.EnvState) and stamp - episode.cloth_ns >= 1e9 / CLOTH_HZ:
            cloth = scene.cloth(message)
            if cloth is not None:
                episode.file.write(ch.CLOTH.key(), cloth, log_ns, stamp)
                episode.cloth_ns = stamp

    def _count_drop(self, topic: str, log_ns: int) -> None:
        episode = self._episode
        if episode is None:
            return
        count = episode.dropped.setdefault(topic, [0, log_ns, log_ns])
        count[0] += 1
        count[2] = log_ns
        episode.frames_dropped += 1
        self.frames_dropped += 1

    def _report_drops(self, episode: _Episode, topic: str) -> None:
        """A gap in a camera stream becomes a "frames_dropped" event before its next frame."""
        gap = episode.dropped.pop(topic, None)
        if gap is None:
            return
        event = m.Event(
            header=m.Header(stamp_ns=gap[2], seq=0, robot=m.ENV_ID),
            source="recorder",
            kind="frames_dropped",
            detail={"topic": topic, "count": str(gap[0]), "first_ns": str(gap[1]), "last_ns": str(gap[2])},
        )
        episode.file.write(ch.EVENTS.key(), event, gap[2])

    def _start_episode(self, meta: EpisodeMeta) -> int:
        if self._episode is not None:
            raise RecordingError(f"episode {self._episode.index} is still recording: stop it first")
        started_ns = time.time_ns()
        file, index = self._claim_episode_file()
        try:
            file.metadata(ch.EPISODE_METADATA, meta.record(index, started_ns))
            scene = None
            if self.model is not None:
                model = self.model
                file.attachment(ch.MODEL_ATTACHMENT, "application/xml", model.mjcf.encode(), started_ns)
                for name, data in model.assets.items():
                    file.attachment(f"assets/{name}", "application/octet-stream", data, started_ns)
                rest = msgspec.json.encode(msgspec.structs.replace(model, mjcf="", assets={}))
                file.attachment(ch.SCENE_ATTACHMENT, "application/json", rest, started_ns)
                scene = self._scene_of(model)
            file.flush()
        except RecordingError:
            file.discard()  # it holds no data: a failed start leaves nothing, and its number stays free
            raise
        self._next_index = index + 1
        self._episode = _Episode(index, file, started_ns, scene=scene)
        with self._lock:
            self.episode_index = index
            self.error = ""
        return index

    def _scene_of(self, model: m.DescriptionReply) -> FoxgloveScene | None:
        """The model's Foxglove scene (built once per model); None, with a warning, for a model
        MuJoCo cannot load: the episode records all the same, without links."""
        if self._scene is None or self._scene[0] is not model:
            try:
                self._scene = (model, FoxgloveScene(model))
            except (ValueError, KeyError, StopIteration) as error:
                log.warning("no Foxglove links for this model: %s", error)
                self._scene = (model, None)
        return self._scene[1]

    def _new_session_file(self, now: float) -> McapFile:
        """This process's session log; a second recorder of it within the same second takes _PID-1."""
        claimed = claim_file(lambda attempt: self.layout.session_path(os.getpid(), now, attempt), 0, self._opener, 100)
        if claimed is None:
            raise RecordingError(f"{self.layout.sessions}: 100 session logs of process {os.getpid()} in one second")
        return claimed[0]

    def _claim_episode_file(self) -> tuple[McapFile, int]:
        """The next free episode number and its new file. Another console recording into this
        dataset may take a number between the scan and the claim: then the next one is tried."""
        first = max(self.layout.next_index(), self._next_index)  # none this console used, even if moved away
        claimed = claim_file(self.layout.episode_path, first, self._opener)
        assert claimed is not None  # unbounded: some number is always free
        return claimed

    def _stop_episode(self, outcome: str, notes: str) -> EpisodeResult:
        episode = self._episode
        if episode is None:
            raise RecordingError(f"no episode is recording{f' ({self.error})' if self.error else ''}")
        ended_ns = time.time_ns()
        self._clear_episode()
        try:
            for topic in list(episode.dropped):
                self._report_drops(episode, topic)
            duration_s = (ended_ns - episode.started_ns) / 1e9
            episode.file.metadata(
                ch.OUTCOME_METADATA,
                {
                    "outcome": outcome,
                    "notes": notes,
                    "ended_ns": str(ended_ns),
                    "duration_s": f"{duration_s:.3f}",
                    "frames_dropped": str(episode.frames_dropped),
                    METADATA_KEY: episode.offline.record(),
                },
            )
            path = episode.file.finish()
        except RecordingError as error:
            episode.file.abandon()
            self.error = str(error)
            raise
        return EpisodeResult(episode.index, path, outcome, duration_s, episode.file.messages, episode.frames_dropped)

    def _clear_episode(self) -> None:
        self._episode = None
        with self._lock:
            self.episode_index = None
            self._frames.clear()

    def _fail(self, reason: str) -> None:
        episode = self._episode
        assert episode is not None
        message = f"episode {episode.index} stopped: {reason}"
        log.error("%s; its data up to the last flush is in %s", message, episode.file.partial)
        episode.file.abandon()
        self._clear_episode()
        self.error = message

    def _flush(self) -> None:
        if self._episode is not None:
            try:
                self._episode.file.flush()
            except RecordingError as error:
                self._fail(str(error))
        if self._session is not None:
            try:
                self._session.flush()
            except RecordingError as error:
                self._session_failed(error)

    def _close_session(self) -> None:
        if self._session is None:
            return
        try:
            self._session.finish()
            self._session = None
        except RecordingError as error:
            self._session_failed(error)

    def _session_failed(self, error: RecordingError) -> None:
        """The session log stops (its .partial file is recovered on the next start); episodes go on."""
        log.error("session log stopped: %s", error)
        assert self._session is not None
        self._session.abandon()
        self._session = None
