"""How the paired pipelines' failed eval rollouts end: who still holds the board at the
timeout, and where it is (on the table, up, or fallen off it). Run from the repository root with
the seeds' run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/finetune-lr-1e-5/how_rollouts_end.py RUN_DIR/train-seed-0 ...
"""

import sys
from collections import Counter
from pathlib import Path

import msgspec
from mcap.reader import make_reader

from datastore.catalog import list_episodes
from server.eval.checkpoints import DOWN_M, holding_sides
from server.eval.proposals import method_of
from server.protocol import messages as m

FALLEN_M = -0.1  # the board this far below where it started: off the table, on the floor
ENDINGS = ("both hold it on the table", "both hold it up", "A alone holds it", "B alone holds it", "fallen", "let go")


def first_and_last_env(path: Path) -> tuple[m.EnvState, m.EnvState]:
    """The rollout's first and last environment states, as recorded (JSON)."""
    with path.open("rb") as f:
        datas = [msg.data for _, _, msg in make_reader(f).iter_messages(topics=["/env/state"])]
    return msgspec.json.decode(datas[0], type=m.EnvState), msgspec.json.decode(datas[-1], type=m.EnvState)


def ending(first: m.EnvState, last: m.EnvState) -> str:
    rise = last.object_pose[2] - first.object_pose[2]
    holders = holding_sides(last, "board")
    if holders >= {"A", "B"}:
        return "both hold it on the table" if rise < DOWN_M["painting"] else "both hold it up"
    if holders:
        return f"{holders.pop()} alone holds it"
    return "fallen" if rise < FALLEN_M else "let go"


def main(runs: list[Path]) -> None:
    print("| run | pipeline | failed / rollouts | " + " | ".join(ENDINGS) + " |")
    print("|---|---|---|" + "---|" * len(ENDINGS))
    for run in runs:
        rows: dict[str, Counter[str]] = {}
        totals: Counter[str] = Counter()
        for info in list_episodes(run / "dataset")[0]:
            if info.stage != "eval" or len(info.policies) != 2 or info.outcome not in ("success", "failure"):
                continue
            method = method_of(info)
            totals[method] += 1
            if info.outcome == "failure":
                rows.setdefault(method, Counter())[ending(*first_and_last_env(info.path))] += 1
        for method in sorted(totals):
            counts = rows.get(method, Counter())
            cells = " | ".join(str(counts[e]) for e in ENDINGS)
            print(f"| {run.name} | {method} | {sum(counts.values())} / {totals[method]} | {cells} |")


if __name__ == "__main__":
    main([Path(arg) for arg in sys.argv[1:]])
