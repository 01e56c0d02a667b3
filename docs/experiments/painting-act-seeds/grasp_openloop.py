"""Open loop on robot A's Stage-1 demonstrations (the same 10 in every seed's run) in the
reach-and-grasp phase (1.8-3.6 s): how far the actions pi_A1 and pi_A3 predict for the next 10
ticks are from the demonstrator's, per action group (mean absolute error), and how often each
closes a gripper where the demonstrator's is still open. Run from the repository root with the
seeds' run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/grasp_openloop.py RUN_DIR/train-seed-0 ...
"""

import sys
from pathlib import Path

import numpy as np

from policies.openloop import predicted_chunk, reader_for
from policies.training import load_model
from server.protocol.layout import BASE, LEFT_ARM, LEFT_GRIPPER, RIGHT_ARM, RIGHT_GRIPPER

TICK_S = 0.02
WINDOW_S = (1.8, 3.6)
GROUPS = {"base": list(BASE), "arms": [*LEFT_ARM, *RIGHT_ARM], "grippers": [LEFT_GRIPPER, RIGHT_GRIPPER]}


def probe(run: Path, name: str) -> str:
    model, _ = load_model(run / "checkpoints" / f"{name}.pt")
    reader = reader_for(
        model,
        run / "dataset",
        stages=("stage1",),
        robots=("A",),
    )
    errors: dict[str, list[float]] = {group: [] for group in GROUPS}
    early_close = open_target = 0
    for i in range(len(reader)):
        sample = reader.sample(i)
        if not WINDOW_S[0] <= int(sample["tick"]) * TICK_S <= WINDOW_S[1]:
            continue
        chunk = predicted_chunk(model, sample)
        target = sample["target"]
        for group, dims in GROUPS.items():
            errors[group].append(float(np.abs(chunk[:10, dims] - target[:10, dims]).mean()))
        grippers = GROUPS["grippers"]
        is_open = target[0, grippers] < 0.5
        open_target += int(is_open.sum())
        early_close += int((is_open & (chunk[0, grippers] > 0.5)).sum())
    cells = " | ".join(f"{np.mean(errors[g]):.4f}" for g in GROUPS)
    share = early_close / open_target if open_target else float("nan")
    return f"| {run.name} | {name} | {len(errors['base'])} | {cells} | {early_close}/{open_target} ({share:.2f}) |"


def main(runs: list[Path]) -> None:
    print("| run | policy | samples | base MAE | arms MAE | grippers MAE | closes where the demonstrator is open |")
    print("|---|---|---|---|---|---|---|")
    for run in runs:
        for name in ("pi_A1", "pi_A3"):
            print(probe(run, name), flush=True)


if __name__ == "__main__":
    main([Path(arg) for arg in sys.argv[1:]])
