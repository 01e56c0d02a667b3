"""Does the fine-tuned pi_A3 (and pi_A1 before it) open A's grippers where its training data let
go? A's samples of Stage 1 and Stage 3 just before letting go: the recorded grippers still closed
(both at least 0.9) and opened (both under 0.5) 0.5 s later, within the chunk (the demonstrators
and the corrector ramp the grippers open over about 0.3 s). For each, whether each model's chunk
opens them by then too, the samples' loss weight, and whether a person drove the grippers at
that tick (the recorded mask: the demonstrator in Stage 1, the corrector in Stage 3). Run from
the repository root with a run folder:

    .venv/bin/python docs/experiments/painting-act-seeds/stage3-holds/release_openloop.py RUN_DIR [PI_A3]

PI_A3: another checkpoint in pi_A3's place (one trained outside the run, on its dataset).
"""

import json
import sys
from pathlib import Path

import numpy as np

from datastore.episode_arrays import load_episode
from policies.openloop import predicted_chunk, reader_for
from policies.training import load_model
from server.protocol.layout import LEFT_GRIPPER, RIGHT_GRIPPER

GRIPPERS = [LEFT_GRIPPER, RIGHT_GRIPPER]
OPEN, CLOSED = 0.5, 0.9
AHEAD = 25  # ticks: 0.5 s


def main(root: Path, pi_a3: Path | None = None) -> None:
    paths = {"pi_A1": root / "checkpoints" / "pi_A1.pt", "pi_A3": pi_a3 or root / "checkpoints" / "pi_A3.pt"}
    models = {name: load_model(path)[0] for name, path in paths.items()}
    settings = json.loads((root / "experiment.json").read_text())["preset"]  # the weights pi_A3 was trained with
    print("| stage | release samples | driven by a person | mean weight | pi_A1 opens too | pi_A3 opens too |")
    print("|---|---|---|---|---|---|")
    for stage in ("stage1", "stage3"):
        reader = reader_for(  # a run with --cameras: its policies see them
            models["pi_A3"],
            root / "dataset",
            stages=(stage,),
            robots=("A",),
            intervention_weight=settings["intervention_weight"],
            intervention_ticks=settings["intervention_ticks"],
        )
        masks = {info.index: load_episode(info.path, ("A",)).robots["A"].mask for info in reader.episodes}
        weights, by_person, opens = [], [], {name: [] for name in models}
        for i in range(len(reader)):
            sample = reader.sample(i)
            target = sample["target"]
            if not (target[0, GRIPPERS].min() >= CLOSED and target[AHEAD, GRIPPERS].max() < OPEN):
                continue
            if not sample["loss_mask"][AHEAD, GRIPPERS].all():
                continue  # the opening is not a label (a policy's own rollout)
            weights.append(float(sample["weight"]))
            by_person.append(bool(masks[int(sample["episode"])][int(sample["tick"]), GRIPPERS].any()))
            for name, each in models.items():
                predicted = predicted_chunk(each, sample)
                opens[name].append(bool(predicted[AHEAD, GRIPPERS].max() < OPEN))
        n = len(weights)
        cells = [str(n), str(sum(by_person)), f"{np.mean(weights):.2f}" if n else "-"]
        cells += [f"{sum(opens[name])}/{n}" for name in models]
        print(f"| {stage} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) == 3 else None)
