"""Did pi_A3 learn the corrector's base stops? Open loop on every fourth of A's Stage-3 samples
whose only label at the sample's tick is the base (dims 0-2: a base correction, e.g. a stop at the
table's edge or for a stalled B): the share whose lateral base command (base_vy) is over
0.03 m/s, in the labels and in pi_A1's and pi_A3's predictions for that tick. Run from the
repository root with a run folder:

    .venv/bin/python docs/experiments/painting-act-seeds/letgo-at-rest/base_stops_openloop.py RUN_DIR
"""

import sys
from pathlib import Path

import numpy as np

from policies.openloop import predicted_chunk, reader_for
from policies.training import load_model

BASE_VY = 1
MOVING = 0.03  # m/s
EVERY = 4


def main(root: Path) -> None:
    models = {name: load_model(root / "checkpoints" / f"{name}.pt")[0] for name in ("pi_A1", "pi_A3")}
    reader = reader_for(models["pi_A3"], root / "dataset", stages=("stage3",), robots=("A",))
    moving: dict[str, list[bool]] = {"labels": [], **{name: [] for name in models}}
    base_only = 0
    for i in range(len(reader)):
        sample = reader.sample(i)
        mask = sample["loss_mask"][0]
        if not (mask[:3].all() and not mask[3:].any()):
            continue
        base_only += 1
        if (base_only - 1) % EVERY:
            continue
        moving["labels"].append(bool(abs(sample["target"][0, BASE_VY]) > MOVING))
        for name, model in models.items():
            predicted = predicted_chunk(model, sample)
            moving[name].append(bool(abs(predicted[0, BASE_VY]) > MOVING))
    checked = len(moving["labels"])
    print(f"{base_only} base-only samples, {checked} checked")
    print("| base_vy over 0.03 m/s in | samples | share |")
    print("|---|---|---|")
    for name, flags in moving.items():
        print(f"| {name} | {sum(flags)}/{checked} | {np.mean(flags):.1%} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
