"""Open loop on robot A's Stage-1 demonstrations: where the demonstrator carries the board
sideways (its base_vy command over 0.05 m/s), the base_vy that each of pi_A1, the pi_A3 from 3
Stage-3 episodes and the pi_A3 from 10 predicts for the next 10 ticks. Run from the repository
root, with the run folder of this experiment:

    .venv/bin/python docs/experiments/painting-act-stage3x10/base_openloop.py RUN_DIR [SUPERSEDED_PI_A3]
"""

import sys
from pathlib import Path

import numpy as np

from policies.openloop import predicted_chunk, reader_for
from policies.training import load_model

BASE_VY = 1
CARRYING = 0.05  # m/s


def main(root: Path, earlier: Path | None) -> None:
    models = {
        "pi_A1": root / "checkpoints" / "pi_A1.pt",
        "pi_A3 (10 Stage-3 episodes)": root / "checkpoints" / "pi_A3.pt",
    }
    if earlier is not None:
        models["pi_A3 (3 Stage-3 episodes)"] = earlier
    for name, path in models.items():
        model, _ = load_model(path)
        reader = reader_for(
            model,
            root / "dataset",
            stages=("stage1",),
            robots=("A",),
        )
        wanted, predicted = [], []
        for i in range(len(reader)):
            sample = reader.sample(i)
            target = sample["target"][:10, BASE_VY]
            if not (sample["loss_mask"][:10, BASE_VY].all() and abs(target.mean()) > CARRYING):
                continue
            chunk = predicted_chunk(model, sample)
            wanted.append(target.mean())
            predicted.append(chunk[:10, BASE_VY].mean())
        w, p = np.abs(wanted), np.abs(predicted)
        print(
            f"{name}: {len(w)} carrying ticks, demonstrated |base_vy| median {np.median(w):.3f} m/s, "
            f"predicted median {np.median(p):.3f} m/s, predicted under half the demonstration at "
            f"{np.mean(p < 0.5 * w):.0%} of them"
        )


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else None)
