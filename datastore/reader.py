"""The training backend's reader: samples at the control rate, per robot, from a dataset.

A sample at tick t of one robot:
- history: HISTORY_FRAMES ticks out of the last `history` (t included), sampled
  logarithmically (denser near now), oldest first: state (position, velocity), arm torques,
  the previous action (the one applied at the tick before each), optionally camera images;
  with a validity flag for ticks before the episode start (or, with `history_start="held"`,
  those ticks read as the robot standing still, holding, where it started);
- target: the K actions from t on (zero past the episode end);
- loss mask (K x 17): the recorded intervention mask, one exactly where a person drove that dim
  on that tick (every dim of the teleoperated robot in a demonstration, the corrected dims of a
  stage 3 intervention), whatever the stage: zero where a policy or nobody drove, on ticks a
  safety override drove, and past the episode end. A policy's own rollout is never a label;
- weight: `intervention_weight` when a person corrected any dim at t in stage 3, else 1. With
  `intervention_ticks` N > 0, an intervention (a run of such ticks) longer than N shares
  `intervention_weight` x N among its ticks, so one long hold weighs no more than a short
  correction (a tick of it may then weigh less than a demonstration's).
With `lead_in` (the default), a stage 3 sample at one of the policy's own ticks just before an
intervention learns the intervention's labels its chunk reaches (the person's actions ahead of
it). Without, stage 3 supervises only samples at ticks a person drove, each its own
intervention's labels to that intervention's end: a correction at a moment the policy cannot
foresee (a partner paused at random) is then not learnt as a stop that may come any time.
With `approved_weight` W > 0, a stage 3 episode that succeeded also supervises the policy's own
ticks, every dim, at weight W: the person watched and let the policy run, an implicit approval
(Spencer et al., "Learning from Interventions", RSS 2020), except on the APPROVAL_GAP_S (datastore.loss_mask) before
each intervention (what the person stepped in on): a contrast for the corrections, what the
policy did where nobody had to step in. A sample at such a
tick learns its own run of approved ticks without `lead_in`, and everything its chunk reaches
with it. Off (0, the default), a policy's own rollout is never a label.
Neither the history nor the chunk crosses an offline gap of the robot (datastore/offline.py):
each stretch of ticks between gaps is treated like an episode of its own.
Episodes are chosen by stage, robot, task and outcome from their metadata (no full scan).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args

import cv2
import numpy as np

from server.protocol.layout import BASE

from . import channels as ch
from .catalog import EpisodeInfo, list_episodes
from .episode_arrays import EpisodeArrays, RobotArrays, load_episode
from .loss_mask import LabelRules, supervision
from .offline import segment_ends


def log_offsets(history: int, frames: int) -> np.ndarray:
    """`frames` distinct tick offsets back from now in [0, history - 1], log-spaced: 0 and
    history - 1 always, dense near 0. (30, 12) -> 0 1 2 3 4 5 6 8 11 15 21 29."""
    if not 1 <= frames <= history:
        raise ValueError(f"need 1 <= frames ({frames}) <= history ({history})")
    if frames == 1:
        return np.zeros(1, dtype=np.int64)
    out: list[int] = []
    for value in np.geomspace(1.0, history, frames) - 1.0:
        out.append(max(round(float(value)), out[-1] + 1 if out else 0))
    shift = out[-1] - (history - 1)
    if shift > 0:  # pushed past the window by the distinctness rule: pull the tail back in
        for i in range(len(out) - 1, 0, -1):
            out[i] = min(out[i], history - 1 - (len(out) - 1 - i))
    return np.array(out, dtype=np.int64)


HistoryStart = Literal["invalid", "held"]


def held_action(position: np.ndarray) -> np.ndarray:
    """The action that holds a robot at proprio `position`: zero base velocity, arms and grippers
    where they are (what the console applies while it holds a robot still)."""
    action = np.array(position, dtype=np.float64, copy=True)
    action[list(BASE)] = 0.0
    return action


def check_history_start(start: str) -> None:
    if start not in get_args(HistoryStart):
        raise ValueError(f"unknown history start {start!r}; choose one of {get_args(HistoryStart)}")


@dataclass(frozen=True)
class ReaderConfig:
    history: int = 30
    history_frames: int = 12
    history_start: HistoryStart = "invalid"
    """History slots before a stretch's first tick: "invalid" (flagged, prev action zero) or
    "held" (as if the robot had stood still there, holding: valid, prev action the hold)."""
    chunk: int = 100  # K
    intervention_weight: float = 5.0
    intervention_ticks: int = 0  # > 0: an intervention longer than this shares weight x this many ticks
    stages: tuple[str, ...] = ()  # empty: all
    robots: tuple[str, ...] = ("A", "B")
    tasks: tuple[str, ...] = ()
    outcomes: tuple[str, ...] = ()
    cameras: tuple[str, ...] = ()  # camera names ("top", "left_wrist", ...) to return images of
    supervised_only: bool = True  # skip samples whose loss mask is all zero
    lead_in: bool = True  # stage 3: samples before an intervention learn the labels their chunk reaches
    approved_weight: float = 0.0  # stage 3, > 0: a successful episode's policy ticks are labels at this weight
    partner_masks: bool = False  # also return each image's recorded partner mask (Stage 1 masking)

    def __post_init__(self) -> None:
        check_history_start(self.history_start)
        if self.intervention_ticks < 0:
            raise ValueError(
                f"intervention_ticks must be 0 (every tick weighs alike) or more, not {self.intervention_ticks}"
            )
        if not (np.isfinite(self.approved_weight) and self.approved_weight >= 0):
            raise ValueError(f"approved_weight must be 0 (off) or more, not {self.approved_weight}")

    @property
    def supervision(self) -> LabelRules:
        return LabelRules(self.intervention_weight, self.intervention_ticks, self.lead_in, self.approved_weight)


@dataclass
class _Track:
    """One robot of one episode, ready to slice."""

    episode: EpisodeArrays
    robot: str
    arrays: RobotArrays
    loss_mask: np.ndarray  # (T, 17)
    stretch_end: np.ndarray  # (T,) one past the last tick of each tick's stretch
    label_end: np.ndarray  # (T,) one past the last tick whose labels a sample at each tick learns
    weight: np.ndarray  # (T,) each tick's loss weight
    camera_topics: list[str] = field(default_factory=list)


def episode_matches(info: EpisodeInfo, config: ReaderConfig) -> bool:
    return (
        (not config.stages or info.stage in config.stages)
        and (not config.tasks or info.task in config.tasks)
        and (not config.outcomes or info.outcome in config.outcomes)
    )


def _decode(data: bytes, flags: int, what: str) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ValueError(f"{what}: a frame does not decode")
    return image


class DatasetReader:
    def __init__(self, dataset: Path, config: ReaderConfig | None = None) -> None:
        self.config = config or ReaderConfig()
        self.offsets = log_offsets(self.config.history, self.config.history_frames)
        infos, self.problems = list_episodes(Path(dataset))
        self.episodes = [info for info in infos if episode_matches(info, self.config)]
        self._tracks: list[_Track] = []
        self._index: list[tuple[int, int]] = []  # (track, tick)
        for info in self.episodes:
            episode = load_episode(info.path, self.config.robots, images=bool(self.config.cameras))
            for robot, arrays in episode.robots.items():
                ends = segment_ends(arrays.stretch_start)
                labels = supervision(arrays, info.stage, info.outcome, ends, self.config.supervision)
                track = _Track(episode, robot, arrays, labels.loss_mask, ends, labels.label_end, labels.weight)
                track.camera_topics = [self._camera_topic(episode, robot, name) for name in self.config.cameras]
                number = len(self._tracks)
                self._tracks.append(track)
                for tick in range(len(arrays.stamp_ns)):
                    if not self.config.supervised_only or track.loss_mask[tick : track.label_end[tick]].any():
                        self._index.append((number, tick))

    @staticmethod
    def _camera_topic(episode: EpisodeArrays, robot: str, name: str) -> str:
        for owner in (robot, "env"):
            topic = ch.CAMERA.key(owner, name)
            if topic in episode.frames:
                return topic
        raise ValueError(f"episode {episode.info.index} has no camera {name!r} for robot {robot}")

    def __len__(self) -> int:
        return len(self._index)

    def where(self, i: int) -> tuple[int, int]:
        """Sample i's episode index and tick, without building the sample (to pick a few of many)."""
        number, tick = self._index[i]
        return self._tracks[number].episode.info.index, tick

    def sample(self, i: int) -> dict[str, np.ndarray]:
        out, track, at = self._sample_without_images(i)
        for name, topic in zip(self.config.cameras, track.camera_topics, strict=True):
            images, stamps = self._images(track, topic, track.arrays.log_ns[at])
            out[f"image_{name}"] = images
            if self.config.partner_masks:
                out[f"partner_mask_{name}"] = self._masks(track, topic, stamps, images.shape[1:3])
        return out

    def _sample_without_images(self, i: int) -> tuple[dict[str, np.ndarray], _Track, np.ndarray]:
        """Sample i without its images, its track and its history ticks (oldest first)."""
        number, t = self._index[i]
        track = self._tracks[number]
        arrays = track.arrays
        # The tick's stretch (ticks between two offline gaps of the robot) is the sample's whole
        # world: history before it is invalid and the chunk past it unsupervised, as at the
        # episode's own start and end, so no sample crosses a gap.
        first, steps = int(arrays.stretch_start[t]), int(track.stretch_end[t])
        k = self.config.chunk
        past = t - self.offsets[::-1]  # oldest first
        valid = past >= first
        at = np.clip(past, first, None)
        previous = past - 1
        before = held_action(arrays.position[first]) if self.config.history_start == "held" else 0.0
        prev_actions = np.where((previous >= first)[:, None], arrays.action[np.clip(previous, first, None)], before)
        if self.config.history_start == "held":
            valid = np.ones_like(valid)
        future = np.arange(t, t + k)
        inside = future < steps
        target = np.where(inside[:, None], arrays.action[np.clip(future, None, steps - 1)], 0.0)
        labelled = future < int(track.label_end[t])
        loss_mask = np.where(labelled[:, None], track.loss_mask[np.clip(future, None, steps - 1)], False)
        out = {
            "state": np.concatenate([arrays.position[at], arrays.velocity[at]], axis=1).astype(np.float32),
            "torques": arrays.torques[at].astype(np.float32),
            "prev_actions": prev_actions.astype(np.float32),
            "history_valid": valid,
            "target": target.astype(np.float32),
            "loss_mask": loss_mask,
            "weight": np.float32(track.weight[t]),
            "episode": np.int64(track.episode.info.index),
            "tick": np.int64(t),
            "robot": np.array(track.robot),
        }
        return out, track, at

    @staticmethod
    def _images(track: _Track, topic: str, when: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB frames received at or before each of `when`, and their source stamps."""
        stream = track.episode.frames[topic]
        index = stream.index_at(when)
        return DatasetReader._frames(track, topic, index), stream.stamp_ns[index]

    @staticmethod
    def _frames(track: _Track, topic: str, index: np.ndarray) -> np.ndarray:
        """The RGB frames of a camera topic at these indices."""
        stream = track.episode.frames[topic]
        images = [
            _decode(stream.data[j], cv2.IMREAD_COLOR, f"episode {track.episode.info.index}: {topic}") for j in index
        ]
        return np.stack([cv2.cvtColor(image, cv2.COLOR_BGR2RGB) for image in images])

    @staticmethod
    def _masks(track: _Track, topic: str, stamps: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """The partner mask recorded with each image (same stamp); empty where there is none."""
        stream = track.episode.frames.get(f"{topic}_partner_mask")
        by_stamp = {int(s): j for j, s in enumerate(stream.stamp_ns)} if stream is not None else {}
        out = np.zeros((len(stamps), *shape), dtype=bool)
        for i, stamp in enumerate(stamps):
            j = by_stamp.get(int(stamp))
            if j is not None and stream is not None:
                out[i] = _decode(stream.data[j], cv2.IMREAD_GRAYSCALE, f"{topic} partner mask") > 0
        return out

    def arrays(self, images: bool = False) -> dict[str, np.ndarray]:
        """Every sample stacked (images only when asked): for small datasets and tests. Each
        sample holds its own copy of every history image; training uses frame_arrays()."""
        samples = [self.sample(i) for i in range(len(self))]
        keys = [key for key in samples[0] if images or not key.startswith("image_")] if samples else []
        return {key: np.stack([s[key] for s in samples]) for key in keys}

    def frame_arrays(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(samples, frames): every sample stacked as by arrays(), but its `image_{camera}` (and
        `partner_mask_{camera}`) is (F,) indices into frames[same key], each recorded frame decoded
        once: `frames[key][samples[key]]` gives what sample() gives. Samples of one camera
        frame's time share it, so memory grows with the frames, not with samples x history."""
        offsets: dict[tuple[int, str], int] = {}  # (episode, topic) -> its first frame's row
        decoded: dict[str, list[np.ndarray]] = {}
        samples: list[dict[str, np.ndarray]] = []
        for i in range(len(self)):
            out, track, at = self._sample_without_images(i)
            for name, topic in zip(self.config.cameras, track.camera_topics, strict=True):
                stream = track.episode.frames[topic]
                key = (track.episode.info.index, topic)
                if key not in offsets:
                    offsets[key] = len(decoded.setdefault(f"image_{name}", []))
                    self._decode_stream(track, topic, name, decoded)
                out[f"image_{name}"] = offsets[key] + stream.index_at(track.arrays.log_ns[at])
                if self.config.partner_masks:
                    out[f"partner_mask_{name}"] = out[f"image_{name}"]
            samples.append(out)
        stacked = {key: np.stack([s[key] for s in samples]) for key in samples[0]} if samples else {}
        return stacked, {key: np.stack(frames) for key, frames in decoded.items()}

    def _decode_stream(self, track: _Track, topic: str, name: str, decoded: dict[str, list[np.ndarray]]) -> None:
        """Append every frame of an episode's camera (and its partner masks, when asked)."""
        stream = track.episode.frames[topic]
        images = self._frames(track, topic, np.arange(len(stream.data)))
        decoded[f"image_{name}"].extend(images)
        if self.config.partner_masks:
            masks = self._masks(track, topic, stream.stamp_ns, images.shape[1:3])
            decoded.setdefault(f"partner_mask_{name}", []).extend(masks)
