"""When A lets go of the cloth, open loop: for each Stage-3 episode, the first tick after the
lift where the recorded action (the corrector's where it drove the grippers, else pi_A(1)'s)
opens A's grippers below 0.5, and the first where pi_A(1) and pi_A(3), fed the recorded
observations, would open them (the first action of their chunk); and the gripper each predicts
at the recorded opening and 1 s after it. Run from the repository root:

    .venv/bin/python docs/experiments/tablecloth-act-small/openloop_release.py RUN_DIR
"""

import sys
from pathlib import Path

import numpy as np
import torch

from datastore.reader import DatasetReader, ReaderConfig
from policies.training import load_model
from server.protocol.layout import LEFT_ARM, LEFT_GRIPPER, RIGHT_GRIPPER

GRIPPERS = [LEFT_GRIPPER, RIGHT_GRIPPER]
SHOULDER = LEFT_ARM[1]
LIFTED_RAD = -0.4  # A's shoulder beyond this: its side lifted
TICK_S = 0.02
MODELS = ("pi_A1", "pi_A3")


def first_open(grippers: np.ndarray, after: int) -> int | None:
    opened = np.flatnonzero(grippers[after:] < 0.5)
    return int(opened[0]) + after if len(opened) else None


def predicted_grippers(model: torch.nn.Module, samples: list[dict[str, np.ndarray]]) -> np.ndarray:
    """The mean gripper of the first action of the chunk the model predicts at each sample."""
    firsts = []
    for sample in samples:
        batch = {k: torch.from_numpy(np.asarray(v))[None] for k, v in sample.items() if k != "robot"}
        with torch.no_grad():
            firsts.append(model.predict_actions(batch)[0, 0].numpy()[GRIPPERS].mean())
    return np.array(firsts)


def episode_row(episode: int, samples: list[dict[str, np.ndarray]], models: dict[str, torch.nn.Module]) -> list[str]:
    samples.sort(key=lambda s: int(s["tick"]))
    ticks = [int(s["tick"]) for s in samples]
    recorded = np.array([s["target"][0, GRIPPERS].mean() for s in samples])
    driven = [bool(s["loss_mask"][0, GRIPPERS].all()) and float(s["weight"]) > 1 for s in samples]
    lifted = np.flatnonzero(np.array([s["state"][-1, SHOULDER] for s in samples]) < LIFTED_RAD)
    after = int(lifted[0]) if len(lifted) else 0
    predicted = {name: predicted_grippers(model, samples) for name, model in models.items()}
    opening = first_open(recorded, after)

    def when(i: int | None) -> str:
        return "never" if i is None else f"{ticks[i] * TICK_S:.2f}"

    row = [str(episode), when(opening)]
    row.append("" if opening is None else ("corrector" if driven[opening] else "pi_A1"))
    row += [when(first_open(predicted[name], after)) for name in MODELS]
    if opening is not None:
        later = min(opening + int(1.0 / TICK_S), len(samples) - 1)
        row += [f"{predicted[name][opening]:.2f}, {predicted[name][later]:.2f}" for name in MODELS]
    return row


def main(root: Path) -> None:
    models = {name: load_model(root / "checkpoints" / f"{name}.pt")[0] for name in MODELS}
    chunk, frames = models["pi_A3"].config.chunk, models["pi_A3"].config.history_frames
    start = models["pi_A3"].config.history_start  # pi_A3 is fine-tuned from pi_A1: they read it alike
    config = ReaderConfig(history_frames=frames, history_start=start, chunk=chunk, stages=("stage3",), robots=("A",))
    reader = DatasetReader(root / "dataset", config)
    by_episode: dict[int, list[dict[str, np.ndarray]]] = {}
    for i in range(len(reader)):
        sample = reader.sample(i)
        by_episode.setdefault(int(sample["episode"]), []).append(sample)
    columns = ["episode", "recorded opening (s)", "driven by", "pi_A1 would open (s)", "pi_A3 would open (s)"]
    columns += ["pi_A1's gripper then, 1 s later", "pi_A3's"]
    print("| " + " | ".join(columns) + " |")
    print("|---" * len(columns) + "|")
    for episode, samples in sorted(by_episode.items()):
        print("| " + " | ".join(episode_row(episode, samples, models)) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
