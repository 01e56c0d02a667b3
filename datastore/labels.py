"""Review labels of an episode, stored beside its MCAP file (never rewriting it).

`episodes/episode_000007.labels.json` holds what a person decided: the outcome, phase
checkpoints (reached, synchronized, when), yield/wait opportunities and whether the robot
responded correctly, the method name, notes. Proposals made from the recording (server/eval)
have the same shape with source "auto"; `merge` lets a human label override a proposal of the
same checkpoint or opportunity. Files are written atomically (temporary file, then rename).
"""

from __future__ import annotations

import os
from pathlib import Path

import msgspec

from server.protocol.layout import ROBOT_IDS

from . import channels as ch

HUMAN = "human"
AUTO = "auto"
LABEL_SUFFIX = ".labels.json"


class CheckpointLabel(msgspec.Struct, frozen=True):
    index: int  # 1-based, the task's checkpoint order (server/eval/checkpoints.py)
    name: str
    reached: bool
    synced: bool  # both robots completed it within the task's tolerance, without disruption
    time_s: float = -1.0  # since the episode start; -1 when not reached
    source: str = HUMAN


PARTNER_PAUSE = "partner_pause"  # an opportunity made by a recorded partner pause
REVIEWER = "reviewer"  # one a reviewer marked: the partner was delayed or out of phase by itself
TRIGGERS = (PARTNER_PAUSE, REVIEWER)


class YieldLabel(msgspec.Struct, frozen=True):
    opportunity: int  # 1-based: the recorded partner pauses in order, then those a reviewer marked
    robot: str  # the robot expected to yield (its partner was delayed)
    start_s: float  # since the episode start: when the partner's delay began
    end_s: float  # and when it ended
    correct: bool  # it slowed, waited or yielded, and resumed only once the partner did
    source: str = HUMAN
    trigger: str = PARTNER_PAUSE


class EpisodeLabels(msgspec.Struct):
    version: int = 1
    outcome: str = ""  # "" keeps the recorded outcome
    method: str = ""  # "" names the method from the deployed policies
    checkpoints: list[CheckpointLabel] = []
    yields: list[YieldLabel] = []
    notes: str = ""
    labeller: str = ""

    def __post_init__(self) -> None:
        if self.outcome and self.outcome not in ch.OUTCOMES:
            raise ValueError(f"unknown outcome {self.outcome!r}; choose one of {', '.join(ch.OUTCOMES)}")
        indices = [c.index for c in self.checkpoints]
        if len(set(indices)) != len(indices) or any(i < 1 for i in indices):
            raise ValueError("checkpoint labels need distinct indices from 1")
        for checkpoint in self.checkpoints:
            if checkpoint.synced and not checkpoint.reached:
                raise ValueError(f"checkpoint {checkpoint.index} cannot be synchronized without being reached")
        numbers = [y.opportunity for y in self.yields]
        if len(set(numbers)) != len(numbers) or any(n < 1 for n in numbers):
            raise ValueError("yield opportunities need distinct numbers from 1")
        for y in self.yields:
            if y.trigger not in TRIGGERS:
                raise ValueError(
                    f"yield {y.opportunity}: unknown trigger {y.trigger!r}; choose {' or '.join(TRIGGERS)}"
                )
            if y.robot not in ROBOT_IDS:
                raise ValueError(f"yield {y.opportunity}: unknown robot {y.robot!r}")
            if not 0.0 <= y.start_s <= y.end_s:
                raise ValueError(f"yield {y.opportunity}: needs 0 <= start_s <= end_s, got {y.start_s}..{y.end_s}")


def labels_path(episode: Path) -> Path:
    return Path(episode).with_suffix(LABEL_SUFFIX)


def load_labels(episode: Path) -> EpisodeLabels:
    """The episode's human labels; empty when it has none."""
    path = labels_path(episode)
    if not path.exists():
        return EpisodeLabels()
    try:
        return msgspec.json.decode(path.read_bytes(), type=EpisodeLabels)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as error:
        raise ValueError(f"{path}: unreadable labels: {error}") from None


def save_labels(episode: Path, labels: EpisodeLabels) -> Path:
    path = labels_path(episode)
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_bytes(msgspec.json.format(msgspec.json.encode(labels), indent=2))
    with open(temporary, "rb+") as stream:
        os.fsync(stream.fileno())
    os.replace(temporary, path)
    return path


def merge(proposed: EpisodeLabels, human: EpisodeLabels) -> EpisodeLabels:
    """Proposals overridden, item by item, by what a person labelled."""
    checkpoints = {c.index: c for c in proposed.checkpoints} | {c.index: c for c in human.checkpoints}
    yields = {y.opportunity: y for y in proposed.yields} | {y.opportunity: y for y in human.yields}
    return EpisodeLabels(
        outcome=human.outcome or proposed.outcome,
        method=human.method or proposed.method,
        checkpoints=[checkpoints[i] for i in sorted(checkpoints)],
        yields=[yields[i] for i in sorted(yields)],
        notes=human.notes or proposed.notes,
        labeller=human.labeller,
    )
