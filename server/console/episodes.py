"""Episodes as the operator starts and stops them: the GUI panel and the operator API both call
this, which labels the episode from the console's state (who holds which robot) and hands the
writing to the recorder. No viser, no Zenoh here."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import msgspec

from datastore import channels as ch
from datastore.mcap_file import RecordingError
from datastore.recorder import EpisodeMeta, EpisodeResult, Recorder

from .core import ConsoleCore, ControlError


@dataclass(frozen=True)
class EpisodeState:
    index: int  # 0 while none is recording
    stage: str
    error: str  # why the last episode stopped on its own, or why one could not start


class EpisodeControl:
    def __init__(self, core: ConsoleCore, recorder: Recorder | None, console: str, backend: str) -> None:
        self.core = core
        self.recorder = recorder
        self.console = console
        self.backend = backend
        self.task = ""  # from the backend's scene description, once it arrives
        self._stage = ""
        self._lock = threading.Lock()
        self.last_result: EpisodeResult | None = None

    def _recorder(self) -> Recorder:
        if self.recorder is None:
            raise ControlError("recording_off", "this console was started with recording off")
        return self.recorder

    def set_stage(self, client: str, stage: str, robot: str = "") -> None:
        """Choose the collection stage (and, in stage 1, the teleoperated robot); not while an
        episode records (its label would lie)."""
        if self.recorder is not None and self.recorder.episode_index:
            raise ControlError("recording", f"episode {self.recorder.episode_index} is recording; stop it first")
        self.core.set_stage(client, stage, robot)

    def start(self, stage: str = "", seed: int = 0, notes: str = "", client: str = "") -> int:
        """Start an episode of `stage` ("" for the console's stage; another one is chosen first,
        on behalf of `client`). The stage's policies must be running."""
        recorder = self._recorder()
        if not self.task:
            raise ControlError("no_scene", "the backend's scene description has not arrived yet")
        if stage and stage != self.core.stage_name:
            self.set_stage(client, stage)
        rules = self.core.stage
        if rules is None:
            raise ControlError("no_stage", "choose the collection stage first")
        missing = self.core.missing_policies()
        if missing:
            raise ControlError(
                "needs_policy", f"{rules.title} needs a policy running on robot {' and '.join(missing)}; run one first"
            )
        holder = self.core.holder
        labelled = holder is not None and holder.robot == rules.teleoperated
        try:
            meta = EpisodeMeta(
                stage=rules.name,
                task=self.task,
                teleoperated=rules.teleoperated,
                operator=holder.operator if holder is not None and labelled else "",
                seed=seed,
                policies={
                    robot: {"policy": d.policy, "checkpoint": d.checkpoint, "sha256": d.sha256, "backbone": d.backbone}
                    for robot, d in self.core.deployments.items()
                },
                variation={robot: msgspec.structs.asdict(d.variation) for robot, d in self.core.deployments.items()},
                backend=self.backend,
                console=self.console,
                notes=notes,
            )
        except ValueError as error:
            raise ControlError("invalid", str(error)) from None
        with self._lock:
            try:
                index = recorder.start_episode(meta)
            except RecordingError as error:
                raise ControlError("recording_failed", str(error)) from None
            self._stage = rules.name
        self.core.note_event(
            "episode_started", episode=str(index), stage=rules.name, task=self.task, operator=meta.operator
        )
        return index

    def stop(self, outcome: str, notes: str = "") -> EpisodeResult:
        recorder = self._recorder()
        if outcome not in ch.STOP_OUTCOMES:
            raise ControlError("invalid", f"outcome {outcome!r}; choose one of {', '.join(ch.STOP_OUTCOMES)}")
        with self._lock:
            try:
                result = recorder.stop_episode(outcome, notes)
            except RecordingError as error:
                raise ControlError("recording_failed", str(error)) from None
            self.last_result = result
        self.core.note_event("episode_stopped", episode=str(result.index), outcome=outcome, path=str(result.path))
        return result

    def state(self) -> EpisodeState:
        if self.recorder is None:
            return EpisodeState(0, "", "")
        index = self.recorder.episode_index
        return EpisodeState(index or 0, self._stage if index else "", self.recorder.error)
