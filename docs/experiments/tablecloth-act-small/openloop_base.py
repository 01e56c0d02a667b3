"""What pi_A(1) predicts for the base on its own tablecloth demonstrations: the first predicted
vx of each chunk against the demonstrator's, where the robot is backing away (moving) and where
it is about to. Run from the repository root on a run folder:

    .venv/bin/python docs/experiments/tablecloth-act-small/openloop_base.py runs/tablecloth-act-small
"""

import sys
from pathlib import Path

import numpy as np

from policies.openloop import predicted_chunk, reader_for
from policies.training import load_model

VX, STATE_VX = 0, 17  # vx in the action, and in the state (position 17 + velocity 17)


def main(root: Path) -> None:
    model, _ = load_model(root / "checkpoints" / "pi_A1.pt")
    reader = reader_for(
        model,
        root / "dataset",
        stages=("stage1",),
        robots=("A",),
    )
    predicted, wanted, moving = [], [], []
    for i in range(len(reader)):
        sample = reader.sample(i)
        predicted.append(float(predicted_chunk(model, sample)[0, VX]))
        wanted.append(float(sample["target"][0, VX]))
        moving.append(abs(float(sample["state"][-1, STATE_VX])) > 0.03)
    p, w, mv = np.array(predicted), np.array(wanted), np.array(moving)
    print(f"{len(p)} samples; the demonstrator's vx is nonzero in {np.mean(np.abs(w) > 1e-3):.1%} of them")
    print(f"predicted vx: min {p.min():+.4f}, max {p.max():+.4f} m/s")
    print(
        f"while backing away ({mv.sum()} samples): demonstrator {w[mv].mean():+.4f}, predicted {p[mv].mean():+.4f} m/s"
    )


if __name__ == "__main__":
    main(Path(sys.argv[1]))
