"""Configuration of `sai-console serve` and `sai-console demo`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from server.protocol.bus_config import DEFAULT_ENDPOINT, BusConfig
from server.sim.config import SimConfig


@dataclass
class VariationBounds:
    speed_low: float = 0.5
    speed_high: float = 1.5
    noise_std_max: float = 0.05
    delay_ticks_max: int = 25  # 0.5 s at 50 Hz


@dataclass
class ConsoleConfig:
    name: str = "console"
    """Console name in key expressions (sai/v1/console/NAME/...)."""
    backend: str = "sim"
    """The backend whose scene description to show."""
    host: str = "127.0.0.1"
    """Address the web UI binds to. Anything but loopback requires an operator token."""
    port: int = 8080
    token: str | None = None
    """Operator token needed to take control; generated and printed when binding off loopback."""
    control_hz: float = 50.0
    duration_s: float = 0.0
    """Stop after this long; 0 runs until interrupted."""
    replay: list[Path] = field(default_factory=list)
    """Command files (.npy/.npz/.csv, N x 17 at 50 Hz) offered as teleop sources replay:<file name>."""
    dataset: Path = Path("data")
    """Dataset directory: a session log per run and one MCAP file per episode (docs/datastore.md)."""
    variation: VariationBounds = field(default_factory=lambda: VariationBounds())
    """The deployment variation operators may give a deployed policy (Stage 2)."""
    record: bool = True
    """Write the session log and allow episodes; --no-record for a console that only drives."""
    lockstep: bool = False
    """Drive a --lockstep backend: step it once per control tick, after every lockstep participant
    (policy nodes and operators started with --lockstep) has answered the tick. Simulated time
    everywhere; as fast as the slowest participant. Real time (the default) is for people."""
    lockstep_wait_s: float = 10.0
    """Lockstep: how long a tick waits for a participant's ack before stepping without it (counted)."""
    bus: BusConfig = field(default_factory=lambda: BusConfig(connect=[DEFAULT_ENDPOINT]))


@dataclass
class DemoConfig:
    """The simulator and the console in one command."""

    task: str = "painting"
    port: int = 8080
    endpoint: str = DEFAULT_ENDPOINT
    duration_s: float = 0.0
    dataset: Path = Path("data")
    """Where the console records the session log and episodes."""
    policies: bool = True
    """Also run the task's scripted policy on each robot (nodes scripted-A and scripted-B), to
    deploy from the Stage and Eval panels; --no-policies for none."""

    def policy_names(self) -> tuple[str, ...]:
        return tuple(f"scripted-{robot}" for robot in ("A", "B")) if self.policies else ()

    def sim_config(self) -> SimConfig:
        sim = SimConfig(task=self.task, duration_s=self.duration_s)  # type: ignore[arg-type]
        sim.bus.listen = [self.endpoint]
        return sim

    def console_config(self) -> ConsoleConfig:
        return ConsoleConfig(
            port=self.port, duration_s=self.duration_s, dataset=self.dataset, bus=BusConfig(connect=[self.endpoint])
        )
