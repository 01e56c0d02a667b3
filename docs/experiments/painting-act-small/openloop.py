"""Open-loop gripper error of pi_B1 and pi_B2 on their own training episodes, in the reach-grasp
phase (1.8-3.6 s). Run from the repository root:

    .venv/bin/python docs/experiments/painting-act-small/openloop.py runs/painting-act-small
"""

import sys
from pathlib import Path

import numpy as np

from policies.openloop import predicted_chunk, reader_for
from policies.training import load_model
from server.protocol.layout import LEFT_GRIPPER, RIGHT_GRIPPER

GRIPPERS = [LEFT_GRIPPER, RIGHT_GRIPPER]
TICK_S = 0.02


def main(root: Path) -> None:
    for name, stages in (("pi_B1", ("stage1",)), ("pi_B2", ("stage2",))):
        model, _ = load_model(root / "checkpoints" / f"{name}.pt")
        reader = reader_for(
            model,
            root / "dataset",
            stages=stages,
            robots=("B",),
        )
        errors, predicted, wanted = [], [], []
        for i in range(len(reader)):
            sample = reader.sample(i)
            if not 1.8 <= int(sample["tick"]) * TICK_S <= 3.6:
                continue
            chunk = predicted_chunk(model, sample)
            errors.append(np.abs(chunk[:10, GRIPPERS] - sample["target"][:10, GRIPPERS]).mean())
            wanted.append(sample["target"][0, GRIPPERS].mean())
            predicted.append(chunk[0, GRIPPERS].mean())
        wanted_a, predicted_a = np.array(wanted), np.array(predicted)
        print(
            f"{name}: {len(errors)} samples, gripper L1 over the first 10 steps: median {np.median(errors):.3f}; "
            f"closed in the target {np.mean(wanted_a > 0.5):.2f}, predicted {np.mean(predicted_a > 0.5):.2f}; "
            f"where the target is closed the prediction averages {predicted_a[wanted_a > 0.5].mean():.2f}"
        )


if __name__ == "__main__":
    main(Path(sys.argv[1]))
