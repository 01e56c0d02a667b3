"""When robot A closes its grippers against when it first holds the board, per pipeline of a
painting run's eval rollouts: from each episode's place_timeline.py rows (0.25 s apart), the first
row with A's measured left gripper above 0.9 and the first row whose holder includes A. A gripper
closed more than 1 s before A holds (or A never holding) is a grasp that missed the handles.
Run from the repository root:

    .venv/bin/python docs/experiments/painting-diffusion-small/grasp_timing.py RUN_DIR
"""

import subprocess
import sys
from pathlib import Path

from datastore.catalog import list_episodes
from server.eval.proposals import method_of

TIMELINE = Path(__file__).parents[1] / "painting-act-small" / "place_timeline.py"
PIPELINES = {"pi_A1.pt + pi_B1.pt": "independent", "pi_A1.pt + pi_B2.pt": "partner", "pi_A3.pt + pi_B2.pt": "sai"}


def closed_and_held(episode: Path) -> tuple[float | None, float | None]:
    rows = subprocess.run(
        [sys.executable, str(TIMELINE), str(episode), "0"], capture_output=True, text=True, check=True
    )
    closed = held = None
    for line in rows.stdout.splitlines()[2:]:
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        t, holder, gripper = float(cells[0]), cells[2], float(cells[5])
        closed = t if closed is None and gripper > 0.9 else closed
        held = t if held is None and "A" in holder else held
    return closed, held


def main(run: Path) -> None:
    infos, _ = list_episodes(run / "dataset")
    counts: dict[str, list[int]] = {name: [0, 0, 0, 0] for name in PIPELINES.values()}  # rollouts, never, late, missed
    for info in infos:
        name = PIPELINES.get(method_of(info)) if info.stage == "eval" else None
        if name is None or info.outcome not in ("success", "failure"):
            continue
        closed, held = closed_and_held(info.path)
        row = counts[name]
        row[0] += 1
        row[1] += held is None
        row[2] += held is not None and held > 5.0
        row[3] += closed is not None and (held is None or held - closed > 1.0)
    print("| pipeline | rollouts | A never holds | A holds after 5 s | A closed > 1 s before holding, or never held |")
    print("|---|---|---|---|---|")
    for name, (n, never, late, missed) in counts.items():
        print(f"| {name} | {n} | {never} | {late} | {missed} |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
