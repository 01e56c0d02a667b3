"""Is the carry slowed at every step of the chunk, or further ahead? Open loop on robot A's Stage-1
samples where the demonstrator carries the board sideways (its base_vy over 0.05 m/s for the
chunk's first 10 ticks), the lateral base command each model predicts at chunk positions 0 to 99
(0 is the sample's own tick), beside the demonstrator's at that position (where it is still a
label); then the same at position 0 and over the chunk, by how far A's base has carried. A
policy node's temporal ensembling averages, for each tick, the chunks of the last 100 ticks:
position k of the chunk predicted k ticks before. Medians over every EVERY-th such sample. Run
from the repository root with a run folder, and any other checkpoints of A to compare:

    .venv/bin/python docs/experiments/painting-act-seeds/carry-lag/carry_chunk.py RUN_DIR [CHECKPOINT ...]
"""

import sys
from pathlib import Path

import numpy as np

from policies.openloop import checkpoint_labels, predicted_chunk, reader_for
from policies.training import load_model

BASE_VY = 1
CARRYING = 0.05  # m/s
POSITIONS = (0, 10, 25, 50, 75, 99)
EVERY = 3
TRAVEL_BINS = (0.0, 0.1, 0.2, 0.3, 1.0)  # m of A's base y from where it started


def main(root: Path, others: list[Path]) -> None:
    paths = [root / "checkpoints" / f"{name}.pt" for name in ("pi_A1", "pi_A3")] + others
    models = {name: load_model(path)[0] for name, path in zip(checkpoint_labels(paths), paths, strict=True)}
    first = next(iter(models.values()))  # they read samples alike: one family of checkpoints
    reader = reader_for(first, root / "dataset", stages=("stage1",), robots=("A",))
    rows: dict[str, list[np.ndarray]] = {"demonstrator": [], **{name: [] for name in models}}
    travel: list[float] = []
    starts: dict[int, float] = {}
    carrying = 0
    for i in range(len(reader)):
        sample = reader.sample(i)
        base_y = float(sample["state"][-1, 1])  # the newest history slot: now
        if int(sample["tick"]) == 0:
            starts[int(sample["episode"])] = base_y
        target = sample["target"][:, BASE_VY]
        if not (sample["loss_mask"][:10, BASE_VY].all() and np.abs(target[:10]).min() > CARRYING):
            continue
        carrying += 1
        if (carrying - 1) % EVERY:
            continue
        labelled = sample["loss_mask"][:, BASE_VY]
        travel.append(abs(base_y - starts[int(sample["episode"])]))
        rows["demonstrator"].append(np.where(labelled, target, np.nan))
        for name, model in models.items():
            rows[name].append(predicted_chunk(model, sample)[:, BASE_VY])
    print(f"{carrying} carrying samples of Stage 1, {len(rows['demonstrator'])} checked\n")
    print("| base_vy (m/s), median | " + " | ".join(f"position {k}" for k in POSITIONS) + " | mean over 0-99 |")
    print("|---|" + "---|" * (len(POSITIONS) + 1))
    for name, values in rows.items():
        table = np.abs(np.stack(values))
        cells = [f"{np.nanmedian(table[:, k]):.3f}" for k in POSITIONS]
        print(f"| {name} | " + " | ".join(cells) + f" | {np.nanmedian(np.nanmean(table, axis=1)):.3f} |")
    bins = np.digitize(travel, TRAVEL_BINS) - 1
    spans = [f"{TRAVEL_BINS[b]:.1f}-{TRAVEL_BINS[b + 1]:.1f} m" for b in range(len(TRAVEL_BINS) - 1)]
    print("\n| base_vy (m/s), median: position 0 / mean over the chunk | " + " | ".join(spans) + " |")
    print("|---|" + "---|" * len(spans))
    counts = [int((bins == b).sum()) for b in range(len(spans))]
    print("| samples | " + " | ".join(str(n) for n in counts) + " |")
    for name, values in rows.items():
        table = np.abs(np.stack(values))
        cells = [
            f"{np.nanmedian(table[bins == b, 0]):.3f} / {np.nanmedian(np.nanmean(table[bins == b], axis=1)):.3f}"
            if counts[b]
            else "-"
            for b in range(len(spans))
        ]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), [Path(arg) for arg in sys.argv[2:]])
