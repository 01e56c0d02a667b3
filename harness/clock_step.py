"""Stepping one process's wall clock (harness/clock_shim.c, preloaded): build the shim once per
source version, and the environment that gives a process a steppable clock."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

SOURCE = Path(__file__).with_name("clock_shim.c")


def unavailable() -> str:
    """Why the shim cannot be built here ("" when it can)."""
    return "" if shutil.which("gcc") else "no C compiler (gcc) to build the clock shim"


def build_shim() -> Path:
    """The shared library, built into the temp directory (keyed by the source's hash)."""
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:16]
    library = Path(tempfile.gettempdir()) / f"sai-clock-shim-{digest}.so"
    if not library.exists():
        partial = library.with_suffix(".so.tmp")
        subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-o", str(partial), str(SOURCE), "-ldl"], check=True)
        partial.rename(library)
    return library


@dataclass(frozen=True)
class SteppableClock:
    offset_file: Path

    def env(self) -> dict[str, str]:
        return {"LD_PRELOAD": str(build_shim()), "SAI_CLOCK_OFFSET_FILE": str(self.offset_file)}

    def step(self, seconds: float) -> None:
        """Move the process's wall clock to `seconds` from the real time (seen within 20 ms)."""
        partial = self.offset_file.with_suffix(".tmp")
        partial.write_text(f"{round(seconds * 1e9)}\n")
        partial.rename(self.offset_file)
