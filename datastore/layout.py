"""The dataset directory (docs/datastore.md):

    DATASET/
      episodes/episode_000001.mcap            one file per episode, closed cleanly or recovered
      episodes/episode_000002.mcap.partial    the episode being recorded (or left by a crash)
      sessions/session_20261213-031500_4242.mcap(.partial)   one log per console run

A file keeps the .partial suffix until it is finished; a finished file is renamed into place
in one step, so a finished name always holds a complete MCAP file with its summary.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path

PARTIAL = ".partial"
EPISODE_RE = re.compile(r"^episode_(\d{6,})\.mcap(\.partial)?$")


@dataclass(frozen=True)
class DatasetLayout:
    root: Path

    @property
    def episodes(self) -> Path:
        return self.root / "episodes"

    @property
    def sessions(self) -> Path:
        return self.root / "sessions"

    def create(self) -> None:
        self.episodes.mkdir(parents=True, exist_ok=True)
        self.sessions.mkdir(parents=True, exist_ok=True)

    def episode_path(self, index: int) -> Path:
        return self.episodes / f"episode_{index:06d}.mcap"

    def session_path(self, pid: int, now: float | None = None, attempt: int = 0) -> Path:
        """The session log of process `pid` started at `now`; a second recorder of one process
        within the same second takes attempt 1 (`_PID-1`), and so on."""
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
        return self.sessions / f"session_{stamp}_{pid}{f'-{attempt}' if attempt else ''}.mcap"

    def episode_files(self) -> list[Path]:
        """Finished episode files, in index order."""
        return sorted(p for p in self.episodes.glob("episode_*.mcap") if EPISODE_RE.match(p.name))

    def partial_files(self) -> list[Path]:
        """Files left open: an episode being recorded now, or one a crash interrupted."""
        return sorted([*self.episodes.glob(f"*{PARTIAL}"), *self.sessions.glob(f"*{PARTIAL}")])

    def next_index(self) -> int:
        """One past the highest episode index present, finished or not."""
        indices = [int(match.group(1)) for p in self.episodes.glob("episode_*") if (match := EPISODE_RE.match(p.name))]
        return max(indices, default=0) + 1


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + PARTIAL)


def finished_path(partial: Path) -> Path:
    if not partial.name.endswith(PARTIAL):
        raise ValueError(f"{partial} is not a .partial file")
    return partial.with_name(partial.name.removesuffix(PARTIAL))


def episode_index(path: Path) -> int | None:
    match = EPISODE_RE.match(path.name)
    return int(match.group(1)) if match else None
