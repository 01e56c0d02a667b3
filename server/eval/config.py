"""Configuration of `sai-console eval`: N rollouts of both deployed policies."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from server.protocol.bus_config import DEFAULT_ENDPOINT, BusConfig

from .checkpoints import checkpoints


@dataclass(frozen=True)
class PausePlan:
    """Hold `robot` for `seconds` when the rollout reaches `checkpoint` (a yield opportunity)."""

    checkpoint: str
    robot: str
    seconds: float

    @staticmethod
    def parse(text: str, task: str) -> PausePlan:
        """'lift:B:1.0' -> pause B for 1.0 s once the 'lift' checkpoint is reached."""
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"pause {text!r}: write CHECKPOINT:ROBOT:SECONDS, e.g. lift:B:1.0")
        name, robot, seconds_text = parts
        names = [c.name for c in checkpoints(task)]
        if name not in names:
            raise ValueError(f"pause {text!r}: {task} has checkpoints {', '.join(names)}")
        if robot not in ("A", "B"):
            raise ValueError(f"pause {text!r}: robot must be A or B")
        try:
            seconds = float(seconds_text)
        except ValueError:
            raise ValueError(f"pause {text!r}: {seconds_text!r} is not a number of seconds") from None
        if not (math.isfinite(seconds) and 0.0 < seconds <= 60.0):
            raise ValueError(f"pause {text!r}: seconds must be in (0, 60]")
        return PausePlan(name, robot, seconds)


@dataclass
class EvalConfig:
    policy_a: str
    """The policy node to deploy on robot A (its name on the bus); "" where the simulator's
    compliant partner takes A's place (`sim --partner human --human-for A`)."""
    policy_b: str
    """The policy node to deploy on robot B; "" where the compliant partner takes B's place."""
    rollouts: int = 10
    first_seed: int = 0
    """Rollout i resets the scene with seed first_seed + i."""
    seeds: list[int] = field(default_factory=list)
    """Exactly these seeds instead, in this order (--rollouts and --first-seed then unused): to run
    a rollout again, or a share of an eval that several backends run."""
    perturbation: float = 1.0
    """Scale of the seeded object-pose perturbation at each reset (0 = none)."""
    pause: list[str] = field(default_factory=list)
    """Partner pauses at phases, CHECKPOINT:ROBOT:SECONDS (e.g. lift:B:1.0); repeat for more."""
    speed_spread: float = 0.0
    """Each robot's policy plays at a speed drawn uniformly in 1 +- this, per rollout seed."""
    max_delay_ticks: int = 0
    """Each robot's policy starts 0..this many ticks late, drawn per rollout seed."""
    noise_std: float = 0.0
    """Gaussian action noise of each deployed policy."""
    timeout_s: float = 30.0
    """A rollout that has not reached its last checkpoint by then is a failure."""
    settle_s: float = 1.0
    """Kept recording after the last checkpoint."""
    lockstep: bool = False
    """Against a --lockstep console and backend: this runner is a lockstep participant (each tick
    waits until it has read the scene), and timeout and settle count simulated time."""
    console: str = "console"
    backend: str = "sim"
    client: str = "eval"
    """This runner's operator-API client name (and the source of its events)."""
    token: str = ""
    """The console's operator token, when it needs one to deploy policies."""
    bus: BusConfig = field(default_factory=lambda: BusConfig(connect=[DEFAULT_ENDPOINT]))

    def seed_list(self) -> list[int]:
        """The seed of each rollout, in order."""
        return list(self.seeds) or [self.first_seed + i for i in range(self.rollouts)]

    def __post_init__(self) -> None:
        if not (self.policy_a or self.policy_b):
            raise ValueError("name a policy node for robot A, B or both")
        if self.rollouts < 1:
            raise ValueError("rollouts must be at least 1")
        if len(set(self.seeds)) != len(self.seeds) or any(seed < 0 for seed in self.seeds):
            raise ValueError("seeds must be distinct and not negative")
        if not (self.timeout_s > 0 and self.settle_s >= 0):
            raise ValueError("timeout_s must be positive and settle_s not negative")


@dataclass
class MetricsConfig:
    """Success, Phase Sync and Yield/Wait per task x method over a dataset's rollouts."""

    dataset: tyro.conf.Positional[Path]
    stages: tuple[str, ...] = ("eval",)
    """Stages whose episodes count as rollouts."""
    csv: Path | None = None
    """Also write the table as CSV here."""
    auto: bool = True
    """Propose checkpoints, outcomes and yield opportunities from the recordings (simulator
    episodes); --no-auto uses only the human labels."""
