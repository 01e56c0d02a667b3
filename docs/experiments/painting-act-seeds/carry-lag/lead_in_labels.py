"""What the lead-in adds to pi_A3's Stage-3 labels. A's Stage-3 samples split by whether the
sample's own tick was driven by the corrector (an intervention sample) or by the policy just before
an intervention (a lead-in sample, whose chunk reaches into it); for each, the base_vy label entries
(chunk positions supervised on dim 1) that stop the base (under 0.03 m/s) and that move it, each
entry counted with its sample's loss weight as pi_A3 was trained (the run's intervention weight and
sharing). Stage 1's for comparison (weight 1). Run from the repository root with a run folder:

    .venv/bin/python docs/experiments/painting-act-seeds/carry-lag/lead_in_labels.py RUN_DIR
"""

import json
import sys
from pathlib import Path

import numpy as np

from datastore.episode_arrays import load_episode
from datastore.reader import DatasetReader, ReaderConfig

BASE_VY = 1
STOPPED = 0.03  # m/s


def main(root: Path) -> None:
    preset = json.loads((root / "experiment.json").read_text())["preset"]
    print("| stage | samples | weighted base_vy labels that stop | that move | weighted arm and gripper labels |")
    print("|---|---|---|---|---|")
    for stage in ("stage3", "stage1"):
        reader = DatasetReader(
            root / "dataset",
            ReaderConfig(
                stages=(stage,),
                robots=("A",),
                intervention_weight=preset["intervention_weight"],
                intervention_ticks=preset["intervention_ticks"],
            ),
        )
        driven = {info.index: load_episode(info.path, ("A",)).robots["A"].mask.any(axis=1) for info in reader.episodes}
        rows: dict[str, list[float]] = {}
        for i in range(len(reader)):
            episode, tick = reader.where(i)
            sample = reader.sample(i)
            kind = "a person's tick" if stage == "stage1" or driven[episode][tick] else "lead-in (the policy's tick)"
            labelled = sample["loss_mask"][:, BASE_VY]
            stops = labelled & (np.abs(sample["target"][:, BASE_VY]) < STOPPED)
            weight = float(sample["weight"])
            row = rows.setdefault(kind, [0, 0.0, 0.0, 0.0])
            row[0] += 1
            row[1] += weight * stops.sum()
            row[2] += weight * (labelled & ~stops).sum()
            row[3] += weight * sample["loss_mask"][:, 3:].sum()
        for kind, (n, stop, move, arms) in rows.items():
            print(f"| {stage}, {kind} | {n:.0f} | {stop:.0f} | {move:.0f} | {arms:.0f} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
