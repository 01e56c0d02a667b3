"""`sai-console data ls|info|check|recover|foxglove-layout`: the dataset from a terminal. Bad paths and broken
files give one clear line each and a non-zero exit, never a traceback."""

from __future__ import annotations

import datetime
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro
from rich.console import Console
from rich.table import Table

from server.protocol.layout import ROBOT_IDS

from .catalog import DatasetError, EpisodeInfo, check_file, list_episodes, read_info
from .file_locks import abandoned
from .foxglove_layout import write_layout
from .layout import PARTIAL, DatasetLayout
from .recover import RecoveryError, recover_file, recover_partial


@dataclass
class DataLs:
    """List a dataset's episodes (from file summaries: fast on any size)."""

    dataset: tyro.conf.Positional[Path]
    stage: str = ""
    """Only this stage (stage1, stage2, stage3, eval)."""


@dataclass
class DataInfo:
    """Everything one episode's metadata and summary say."""

    episode: tyro.conf.Positional[Path]


@dataclass
class DataCheck:
    """Read every message back (CRCs checked) and report problems; exit 1 if any."""

    paths: tyro.conf.Positional[list[Path]]
    """Episode files or dataset directories."""


@dataclass
class DataRecover:
    """Rebuild a file whose recording stopped without closing it (crash, kill, full disk)."""

    path: tyro.conf.Positional[Path]
    """A NAME.mcap.partial file (becomes NAME.mcap), or any unfinished .mcap file."""
    out: Path | None = None
    """Where to write the rebuilt file when PATH is not a .partial file (default NAME.recovered.mcap)."""


@dataclass
class DataFoxgloveLayout:
    """Write a Foxglove layout for SAI recordings: both robots in 3D, the cameras, one robot's
    actions with who drove each dim, and the events (import it in Foxglove, then open an episode)."""

    out: Path = Path("sai.layout.json")
    robot: str = "A"
    """The robot whose wrist cameras, actions and mask the layout shows."""


DataCommand = (
    Annotated[DataLs, tyro.conf.subcommand("ls")]
    | Annotated[DataInfo, tyro.conf.subcommand("info")]
    | Annotated[DataCheck, tyro.conf.subcommand("check")]
    | Annotated[DataRecover, tyro.conf.subcommand("recover")]
    | Annotated[DataFoxgloveLayout, tyro.conf.subcommand("foxglove-layout")]
)


@dataclass
class DataConfig:
    """Inspect, check and recover recorded episodes."""

    command: tyro.conf.OmitArgPrefixes[DataCommand]


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return str(n)


def _when(ns: int) -> str:
    return datetime.datetime.fromtimestamp(ns / 1e9).strftime("%Y-%m-%d %H:%M:%S") if ns else "-"


def run_data(config: DataConfig) -> None:
    console = Console(width=None if sys.stdout.isatty() else 200)  # piped: whole lines, no ellipses
    command = config.command
    try:
        if isinstance(command, DataLs):
            _ls(console, command)
        elif isinstance(command, DataInfo):
            _info(console, read_info(command.episode))
        elif isinstance(command, DataCheck):
            _check(console, command.paths)
        elif isinstance(command, DataRecover):
            _recover(console, command)
        elif isinstance(command, DataFoxgloveLayout):
            if command.robot not in ROBOT_IDS:
                raise SystemExit(f"sai-console data: no robot {command.robot!r}; robots: {', '.join(ROBOT_IDS)}")
            console.print(f"wrote {write_layout(command.out, command.robot)}")
    except (DatasetError, RecoveryError) as error:
        raise SystemExit(f"sai-console data: {error}") from None


def _ls(console: Console, command: DataLs) -> None:
    infos, problems = list_episodes(command.dataset)
    infos = [i for i in infos if not command.stage or i.stage == command.stage]
    table = Table(title=f"{command.dataset}: {len(infos)} episodes")
    for column in ("#", "stage", "task", "teleop", "operator", "outcome", "duration", "offline", "size", "started"):
        table.add_column(column)
    for info in infos:
        table.add_row(
            str(info.index),
            info.stage,
            info.task,
            info.teleoperated or "-",
            info.operator or "-",
            info.outcome or "?",
            f"{info.duration_s:.1f} s",
            info.offline_text(),
            _size(info.size_bytes),
            _when(info.start_ns),
        )
    console.print(table)
    for problem in problems:
        console.print(f"[yellow]{problem}[/yellow]")


def _info(console: Console, info: EpisodeInfo) -> None:
    console.print(f"[bold]{info.path}[/bold]  episode {info.index}, {_size(info.size_bytes)}")
    for key, value in info.meta.items():
        console.print(f"  {key:18} {value}")
    console.print("  ended:" if info.end else "  [yellow]no end record: the episode never ended[/yellow]")
    for key, value in info.end.items():
        console.print(f"    {key:16} {value}")
    console.print(f"  {'robots offline':18} {info.offline_text()}")
    console.print(f"  {'messages':18} {info.messages} from {_when(info.start_ns)} to {_when(info.end_ns)}")
    for topic, count in sorted(info.channels.items()):
        console.print(f"    {topic:40} {count}")


def _check(console: Console, paths: list[Path]) -> None:
    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            layout = DatasetLayout(path)
            if not layout.episodes.is_dir():
                raise DatasetError(f"{path}: not a dataset directory (no episodes/ inside)")
            files += layout.episode_files()
            for partial in layout.partial_files():
                console.print(f"[yellow]{partial}: not finished; `sai-console data recover` rebuilds it[/yellow]")
        else:
            files.append(path)
    bad = 0
    for file in files:
        problems = check_file(file)
        if problems:
            bad += 1
            for problem in problems:
                console.print(f"[red]{problem}[/red]")
        else:
            console.print(f"ok  {file}")
    if bad:
        raise SystemExit(1)


def _recover(console: Console, command: DataRecover) -> None:
    path = command.path
    if path.name.endswith(PARTIAL):
        with abandoned(path) as left_by_a_crash:
            if path.exists() and not left_by_a_crash:
                raise RecoveryError(f"{path} is being recorded by a running console; it is finished when that stops")
            report = recover_partial(path)
    else:
        report = recover_file(path, command.out or path.with_name(path.stem + ".recovered.mcap"))
    console.print(report.summary())
