"""How far A's inputs in Stage 2 (pi_A(1) deployed against B's demonstrator) are from the
Stage-1 data pi_A(1) was trained on, in pi_A(1)'s own normalized units, and what it predicts
for the base's sideways speed along the carry in each stage, and which of its inputs differ most
between the stages where Stage 1 stops carrying (lifted, A's base y 0.2-0.3 m). Run from the
repository root:

    .venv/bin/python docs/experiments/painting-act-small/stage2_inputs.py RUN_DIR [CHECKPOINT]

RUN_DIR is an experiment folder (dataset/, checkpoints/); CHECKPOINT defaults to
RUN_DIR/checkpoints/pi_A1.pt.
"""

import sys
from pathlib import Path

import numpy as np
import torch

from policies.openloop import predicted_chunk, reader_for
from policies.training import load_model
from server.protocol.layout import DIM_NAMES

# The state's position half holds the base pose (odometry x, y, yaw) where the action has velocities.
NAMES = [f"position {n}" for n in ("base_x", "base_y", "base_yaw", *DIM_NAMES[3:])]
NAMES += [f"velocity {n}" for n in DIM_NAMES]
SHOULDER_UP = -0.3  # the left shoulder above this: the board is lifted
STRIDE = 5  # every 5th sample


def samples(root: Path, model, stage: str) -> list[dict]:
    reader = reader_for(
        model,
        root / "dataset",
        stages=(stage,),
        robots=("A",),
        supervised_only=False,  # in Stage 2 a policy drove A: its samples are no label, but they are its inputs
    )
    return [reader.sample(i) for i in range(0, len(reader), STRIDE)]


def main(root: Path, checkpoint: Path) -> None:
    model, _ = load_model(checkpoint)
    norm = model.encoder_history.norm_state
    print(f"{checkpoint}: state dims at the std floor (<= 0.0101): ", end="")
    print(", ".join(f"{NAMES[i]} {float(norm.std[i]):.4f}" for i in range(len(NAMES)) if norm.std[i] <= 0.0101))
    stopping: dict[str, np.ndarray] = {}  # per stage, the mean normalized input where Stage 1 stops
    for stage in ("stage1", "stage2"):
        chosen = samples(root, model, stage)
        newest = torch.from_numpy(np.stack([np.asarray(s["state"])[-1] for s in chosen]))
        z = norm(newest).abs().numpy()
        far = [(NAMES[i], np.median(z[:, i]), np.percentile(z[:, i], 99)) for i in range(len(NAMES))]
        far = [f for f in far if f[2] > 5]
        print(f"\n{stage}: {len(chosen)} samples of A; inputs with a 99th-percentile |z| over 5:")
        for name, median, p99 in far:
            print(f"  {name}: median {median:.1f}, 99th percentile {p99:.1f}")
        rows = []
        for s in chosen:
            state = np.asarray(s["state"])[-1]
            if state[3 + 1] >= SHOULDER_UP:
                continue
            vy = float(predicted_chunk(model, s)[0, 1])
            rows.append((state[1], vy, float(s["target"][0, 1])))
        at_stop = [i for i, s in enumerate(chosen) if state_lifted_at(np.asarray(s["state"])[-1], 0.2, 0.3)]
        stopping[stage] = norm(newest[at_stop]).numpy().mean(axis=0)
        table = np.array(rows).reshape(-1, 3)
        print("  lifted, by A's base y: predicted vy (the vy A was sent)")
        for low, high in ((0.0, 0.2), (0.2, 0.3), (0.3, 0.5), (0.5, 2.0)):
            sel = (table[:, 0] >= low) & (table[:, 0] < high)
            if sel.any():
                predicted, sent = table[sel, 1].mean(), table[sel, 2].mean()
                print(f"  y {low:.1f}-{high:.1f} m: n {sel.sum()}, {predicted:+.3f} ({sent:+.3f}) m/s")
    shift = stopping["stage2"] - stopping["stage1"]
    print("\nlifted at A's base y 0.2-0.3 m, the inputs whose mean differs most (z, stage1 -> stage2):")
    for i in np.argsort(-np.abs(shift))[:8]:
        print(f"  {NAMES[i]}: {stopping['stage1'][i]:+.2f} -> {stopping['stage2'][i]:+.2f}")


def state_lifted_at(state: np.ndarray, low: float, high: float) -> bool:
    return state[3 + 1] < SHOULDER_UP and low <= state[1] < high


if __name__ == "__main__":
    run = Path(sys.argv[1])
    main(run, Path(sys.argv[2]) if len(sys.argv) > 2 else run / "checkpoints" / "pi_A1.pt")
