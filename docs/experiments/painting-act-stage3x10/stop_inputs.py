"""Which of its inputs pi_A3 stops on, beside pi_B(2). Two sets of SAI rollout ticks where A
holds the board: the stopped ticks (A's base still short of the table: base y 0.06-0.14 m, its
last base_vy under 0.01 m/s) and the onset (the 20 ticks up to the last one at which A, base y
at most 0.14 m, still carried at over 0.05 m/s before its first stopped tick). For each tick,
the Partner-Conditioned rollout tick (pi_A1 + pi_B2) where A holds the board at the nearest
base y and carries it (last base_vy over 0.05 m/s). pi_A3 and pi_A1 predict the next 10 ticks'
base_vy on the ticks as recorded, and with one input group at a time (positions, velocities,
the base's measured velocity alone, the arms' and grippers' velocities, arm torques, previous
actions) taken from the carrying tick. The group whose swap makes pi_A3 carry again is what it
slows down and stops on. Run from the repository root, with the run folder of this experiment:

    .venv/bin/python docs/experiments/painting-act-stage3x10/stop_inputs.py RUN_DIR
"""

import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from datastore.catalog import list_episodes
from datastore.reader import DatasetReader, ReaderConfig
from policies.training import load_model
from server.eval.proposals import method_of

BASE_Y, BASE_VY, LEFT_GRIPPER, RIGHT_GRIPPER = 1, 1, 9, 16
MEASURED_VY = 17 + 1  # in the state: the 17 positions, then the velocities (base vx, vy, omega first)
STILL, CARRYING = 0.01, 0.05  # m/s
SHORT = (0.06, 0.14)  # A's base y [m] where pi_A3 stops
ONSET = 20  # ticks (0.4 s)
GROUPS = {"positions": ("state", slice(0, 17)), "velocities": ("state", slice(17, 34))}
GROUPS |= {"base velocities": ("state", slice(17, 20)), "arm and gripper velocities": ("state", slice(20, 34))}
GROUPS |= {"arm torques": ("torques", slice(None)), "previous actions": ("prev_actions", slice(None))}


def samples(root: Path, method: str) -> list[dict[str, np.ndarray]]:
    """Robot A's ticks of one method's eval rollouts, as pi_A3's inputs (held history starts)."""
    with tempfile.TemporaryDirectory() as subset:
        (Path(subset) / "episodes").mkdir()
        for info in list_episodes(root / "dataset")[0]:
            if info.stage == "eval" and method_of(info) == method:
                (Path(subset) / "episodes" / info.path.name).symlink_to(info.path)
        config = ReaderConfig(
            history_frames=12, history_start="held", stages=("eval",), robots=("A",), supervised_only=False
        )
        reader = DatasetReader(Path(subset), config)
        return [reader.sample(i) for i in range(len(reader))]


def holding(sample: dict[str, np.ndarray], low: float = SHORT[0]) -> bool:
    now = sample["state"][-1]
    return bool(now[LEFT_GRIPPER] > 0.5 and now[RIGHT_GRIPPER] > 0.5 and low <= now[BASE_Y] <= SHORT[1])


def predicted_vy(model: torch.nn.Module, batch: list[dict[str, np.ndarray]]) -> np.ndarray:
    keys = [key for key in batch[0] if key != "robot"]
    tensors = {key: torch.from_numpy(np.stack([s[key] for s in batch])) for key in keys}
    with torch.no_grad():
        return model.predict_actions(tensors)[:, :10, BASE_VY].mean(dim=1).numpy()  # type: ignore[operator]


def main(root: Path) -> None:
    sai = [s for s in samples(root, "pi_A3.pt + pi_B2.pt") if holding(s, low=-np.inf)]  # from the start on
    stopped = [s for s in sai if holding(s) and abs(s["prev_actions"][-1, BASE_VY]) < STILL]
    # The onset: in each rollout, the ONSET ticks up to the last one at which A, holding the board
    # short of the stop's far end, still carried (commanded base_vy over CARRYING) before its first
    # stopped tick: where it began to slow down.
    first: dict[int, int] = {}
    for s in stopped:
        first.setdefault(int(s["episode"]), int(s["tick"]))
    last_carrying: dict[int, int] = {}
    for s in sai:
        episode, tick = int(s["episode"]), int(s["tick"])
        if tick < first.get(episode, -1) and s["prev_actions"][-1, BASE_VY] > CARRYING:
            last_carrying[episode] = max(tick, last_carrying.get(episode, -1))
    onset = [s for s in sai if 0 <= last_carrying.get(int(s["episode"]), -99) - int(s["tick"]) < ONSET]
    carrying = [s for s in samples(root, "pi_A1.pt + pi_B2.pt") if holding(s)]
    carrying = [s for s in carrying if s["prev_actions"][-1, BASE_VY] > CARRYING]
    ys = np.array([s["state"][-1, BASE_Y] for s in carrying])
    episodes = len({int(s["episode"]) for s in stopped})
    print(f"{len(stopped)} stopped SAI ticks in {episodes} rollouts; {len(carrying)} carrying PC ticks to swap from")
    print(
        f"onset: the {ONSET} ticks up to each rollout's last carrying tick before its first stop, "
        f"{len(onset)} ticks in {len(last_carrying)} rollouts"
    )
    for title, ticks in (("SAI onset", onset), ("PC carrying", carrying)):
        measured = np.median([t["state"][-1, MEASURED_VY] for t in ticks])
        commanded = np.median([t["prev_actions"][-1, BASE_VY] for t in ticks])
        print(f"{title}: A's base vy measured {measured:.3f} m/s, last commanded {commanded:.3f} m/s (medians)")
    models = {name: load_model(root / "checkpoints" / f"{name}.pt")[0] for name in ("pi_A3", "pi_A1")}
    for title, ticks in (("stopped ticks", stopped), ("onset ticks", onset)):
        nearest = [carrying[int(np.argmin(np.abs(ys - s["state"][-1, BASE_Y])))] for s in ticks]
        variants: dict[str, list[dict[str, np.ndarray]]] = {"as recorded": ticks}
        for group, (key, part) in GROUPS.items():
            swapped = []
            for mine, theirs in zip(ticks, nearest, strict=True):
                sample = {k: np.array(v, copy=True) for k, v in mine.items()}
                sample[key][..., part] = theirs[key][..., part]
                swapped.append(sample)
            variants[f"{group} from the carrying tick"] = swapped
        variants["every input from the carrying tick"] = nearest
        print(f"\n{title}:\n")
        print("| inputs | " + " | ".join(f"{name}: median base_vy [m/s], share > {CARRYING}" for name in models) + " |")
        print("|---|" + "---|" * len(models))
        for name, batch in variants.items():
            cells = []
            for model in models.values():
                vy = np.concatenate([predicted_vy(model, batch[i : i + 256]) for i in range(0, len(batch), 256)])
                cells.append(f"{np.median(vy):.3f}, {np.mean(vy > CARRYING):.0%}")
            print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
