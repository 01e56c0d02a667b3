"""What robot A's own policy proposed while the Stage-3 corrector held it. For each intervention
(a run of corrected ticks): the rules it began and grew with (from the episode's end notes), its
length, and for the base and the grippers, how long each was held and how far into that hold
A's policy had itself gone back to what the hold did, for 0.3 s on end: the base stopped (no base
dim of its proposal above 0.03 in magnitude), the grippers closed (both gripper dims above 0.9;
the hold sends 1.0, as the demonstrations carry). Also the lowest gripper value it proposed while
they were held. A hold the policy already does itself is one a person at the console could hand
back. Run from the repository root with run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/stage3-holds/policy_during_holds.py RUN_DIR ...
"""

import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.protocol.layout import BASE, LEFT_GRIPPER, RIGHT_GRIPPER
from server.teleop.corrector import HAND_BACK_S
from server.teleop.demonstrator import TICK_S

GRIPPERS = [LEFT_GRIPPER, RIGHT_GRIPPER]
AGREE_TICKS = round(HAND_BACK_S / TICK_S)  # as long as the corrector waits in phase before it hands back
CLOSED = 0.9
STOPPED = 0.03


def proposals(path: Path) -> dict[int, np.ndarray]:
    """A's proposals by the stamp of the state each answers."""
    found: dict[int, np.ndarray] = {}
    with open(path, "rb") as stream:
        for _schema, _channel, message in make_reader(stream).iter_messages(topics=[ch.POLICY.key("A")]):
            proposal = json.loads(message.data)
            found[proposal["header"]["stamp_ns"]] = np.array(proposal["action"])
    return found


def corrections(notes: str) -> list[tuple[str, int]]:
    """(rule, corrector tick) from an end note: "5/5 checkpoints; corrections: lift_alone@203, ..."."""
    listed = notes.partition("corrections: ")[2]
    if listed in ("", "none"):
        return []
    return [(item.split("@")[0], int(item.split("@")[1])) for item in listed.split(", ")]


def first_run(flags: np.ndarray, length: int) -> int | None:
    """The first index from which `flags` holds for `length` on end (None: never)."""
    run = 0
    for i, flag in enumerate(flags):
        run = run + 1 if flag else 0
        if run >= length:
            return i - length + 1
    return None


def agreed_after(flags: np.ndarray) -> str:
    found = first_run(flags, AGREE_TICKS)
    return "never" if found is None else str(found)


def main(runs: list[Path]) -> None:
    print(
        "| run | episode | outcome | ticks | rules | base held | policy's base stopped after "
        "| grippers held | policy's grippers closed after | policy's lowest gripper then |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    missing = 0
    for run in runs:
        for info in list_episodes(run / "dataset")[0]:
            if info.stage != "stage3":
                continue
            a = load_episode(info.path).robots["A"]
            proposed = proposals(info.path)
            rules = corrections(info.end.get("notes", ""))
            corrected = (a.mask.any(axis=1) & ~a.override).astype(int)
            edges = np.diff(np.concatenate([[0], corrected, [0]]))
            for start, end in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
                # A tick without a proposal (the policy's start delay, or one not in yet) agrees with nothing.
                nothing = np.full(17, np.nan)
                have = np.array([proposed.get(int(a.stamp_ns[i]), nothing) for i in range(start, end)])
                missing += int(np.isnan(have[:, 0]).sum())
                cells = []
                for dims, agrees in (
                    (list(BASE), np.abs(have[:, list(BASE)]).max(axis=1) < STOPPED),
                    (GRIPPERS, have[:, GRIPPERS].min(axis=1) > CLOSED),
                ):
                    held = a.mask[start:end][:, dims].any(axis=1)
                    if not held.any():
                        cells += ["-", "-"]
                        continue
                    first = int(np.argmax(held))
                    cells += [str(int(held.sum())), agreed_after(agrees[first:])]
                held_grippers = a.mask[start:end][:, GRIPPERS].any(axis=1)
                lowest = np.nanmin(have[held_grippers][:, GRIPPERS]) if held_grippers.any() else None
                cells.append("-" if lowest is None else f"{lowest:.2f}")
                # The rules the corrector named from just before this run to its end (its ticks
                # count from its first decision, a tick or so after the episode's first).
                named = [f"{rule}@{tick}" for rule, tick in rules if start - 3 <= tick <= end + 1]
                print(
                    f"| {run.name} | {info.path.stem} | {info.outcome} | {end - start} | {', '.join(named) or '?'} | "
                    + " | ".join(cells)
                    + " |"
                )
    print(f"\nHeld ticks without a proposal of A's policy at their stamp: {missing}")


if __name__ == "__main__":
    main([Path(arg) for arg in sys.argv[1:]])
