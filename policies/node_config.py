"""`sai-console policy` options (light: the CLI imports this on every start)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from server.protocol.bus_config import DEFAULT_ENDPOINT, BusConfig
from server.protocol.layout import ROBOT_IDS

from .executors import DEFAULT_ALPHA


@dataclass
class PolicyNodeConfig:
    robot: str
    """The robot this policy drives (A or B)."""
    checkpoint: Path | None = None
    """A checkpoint written by `sai-console train` (or give --scripted)."""
    scripted: str = ""
    """Instead of a checkpoint: the scripted policy for this task (painting, tablecloth)."""
    script_speed: float = 1.0
    """Scripted policy: phase speed (0.5 = half speed)."""
    script_delay_s: float = 0.0
    """Scripted policy: start this late."""
    ignore_partner: bool = False
    """Scripted policy: never wait for a partner that lags."""
    name: str = ""
    """Policy name on the bus (sai/v1/policy/NAME/proposal); default policy-<robot>."""
    alpha: float = DEFAULT_ALPHA
    """Temporal-ensembling coefficient."""
    console: str = "console"
    lockstep: bool = False
    """Answer every tick before the console steps a --lockstep backend (a lockstep participant:
    inference runs on each tick and the tick waits for it)."""
    duration_s: float = 0.0
    """Stop after this long; 0 runs until interrupted."""
    threads: int = 0
    """torch's CPU threads for inference; 0 keeps torch's default (one per core). A machine that
    runs several nodes beside a simulator gives each fewer (`sai-console experiment` gives 1)."""
    bus: BusConfig = field(default_factory=lambda: BusConfig(connect=[DEFAULT_ENDPOINT]))

    def __post_init__(self) -> None:
        if self.robot not in ROBOT_IDS:
            raise ValueError(f"unknown robot {self.robot!r}; robots: {', '.join(ROBOT_IDS)}")
        if (self.checkpoint is None) == (not self.scripted):
            raise ValueError("give either --checkpoint PATH or --scripted TASK")
        if self.threads < 0:
            raise ValueError(f"--threads must be 0 (torch's default) or more, not {self.threads}")
