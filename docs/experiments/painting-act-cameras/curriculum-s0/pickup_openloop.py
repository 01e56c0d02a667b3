"""Does pi_A3 open A's grippers at the pick-up? Open loop on A's Stage-1 samples just after the
grasp: the recorded grippers closed (both at least 0.9) now and 0.5 s later, the base not yet 2 cm
from where it started, so the board is held at the table before any carry. For each, whether
pi_A1's and pi_A3's chunks open either gripper (under 0.5) within that 0.5 s. Run from the
repository root with a run folder:

    .venv/bin/python docs/experiments/painting-act-cameras/curriculum-s0/pickup_openloop.py RUN_DIR
"""

import sys
from pathlib import Path

from policies.openloop import predicted_chunk, reader_for
from policies.training import load_model
from server.protocol.layout import LEFT_GRIPPER, RIGHT_GRIPPER

GRIPPERS = [LEFT_GRIPPER, RIGHT_GRIPPER]
OPEN, CLOSED = 0.5, 0.9
AHEAD = 25  # ticks: 0.5 s
NOT_CARRIED_M = 0.02


def main(root: Path) -> None:
    models = {name: load_model(root / "checkpoints" / f"{name}.pt")[0] for name in ("pi_A1", "pi_A3")}
    reader = reader_for(models["pi_A3"], root / "dataset", stages=("stage1",), robots=("A",))
    starts: dict[int, float] = {}
    opens = {name: 0 for name in models}
    checked = 0
    for i in range(len(reader)):
        sample = reader.sample(i)
        target, episode = sample["target"], int(sample["episode"])
        base_y = float(sample["state"][-1, 1])  # the newest history slot: now (position, then velocity)
        if int(sample["tick"]) == 0:
            starts[episode] = base_y  # where the base started
        if not (target[: AHEAD + 1, GRIPPERS].min() >= CLOSED and abs(base_y - starts[episode]) < NOT_CARRIED_M):
            continue
        checked += 1
        for name, model in models.items():
            predicted = predicted_chunk(model, sample)
            opens[name] += bool(predicted[: AHEAD + 1, GRIPPERS].min() < OPEN)
    print("| pick-up samples (closed now and 0.5 s on, base not carried) | pi_A1 opens within 0.5 s | pi_A3 opens |")
    print("|---|---|---|")
    print(f"| {checked} | {opens['pi_A1']}/{checked} | {opens['pi_A3']}/{checked} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
