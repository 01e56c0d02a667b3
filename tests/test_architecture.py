"""The house rules of docs/architecture.md, checked: the packages' import directions (import-linter's
contracts in pyproject.toml) hold, a wrong import breaks them, and no module grows past its size."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("server", "web_panels", "policies", "datastore", "harness", "tests", "benchmarks")
MAX_LINES = 500
MAX_CORE_LINES = 350  # the console core: it orchestrates, the rules live beside it
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache"], cwd=root, capture_output=True, text=True, timeout=120, check=False
    )


def copy_of_the_code(target: Path) -> Path:
    shutil.copy(ROOT / "pyproject.toml", target / "pyproject.toml")
    for package in PACKAGES:
        shutil.copytree(ROOT / package, target / package, ignore=shutil.ignore_patterns("__pycache__"))
    return target


def test_the_import_rules_hold_and_a_wrong_import_breaks_them(tmp_path: Path) -> None:
    kept = lint_imports(ROOT)
    assert kept.returncode == 0, kept.stdout + kept.stderr
    assert "0 broken" in kept.stdout

    # The datastore reaching up into the console (the circle there was, through the stage names).
    broken_root = copy_of_the_code(tmp_path)
    channels = broken_root / "datastore" / "channels.py"
    channels.write_text(channels.read_text() + "\nimport server.console.core  # noqa: E402, F401\n")
    broken = lint_imports(broken_root)
    assert broken.returncode != 0
    assert "datastore is not allowed to import server.console" in broken.stdout, broken.stdout
    assert "datastore.channels -> server.console.core" in broken.stdout, broken.stdout


def test_no_module_is_over_500_lines_and_the_console_core_is_under_350() -> None:
    sizes = {
        path.relative_to(ROOT).as_posix(): len(path.read_text().splitlines())
        for package in PACKAGES
        for path in (ROOT / package).rglob("*.py")
    }
    assert len(sizes) > 200, "the walk found the modules"
    too_long = {path: lines for path, lines in sizes.items() if lines > MAX_LINES}
    assert not too_long, f"modules over {MAX_LINES} lines: {too_long}"
    assert sizes["server/console/core.py"] < MAX_CORE_LINES
