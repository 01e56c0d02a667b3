"""How far each robot's base carried the painting in the paired eval rollouts (y travelled from
its start, in m), by pipeline and outcome, and how long the successful rollouts took. Run from
the repository root with run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/stage3-holds/where_a_stops.py RUN_DIR ...
"""

import sys
from pathlib import Path

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode


def span(values: list[float]) -> str:
    return f"{min(values):.2f}-{max(values):.2f}" if values else "-"


def main(runs: list[Path]) -> None:
    print("| run | A's policy | outcome | rollouts | A's base y travel (m) | B's base y travel (m) | seconds |")
    print("|---|---|---|---|---|---|---|")
    for run in runs:
        found: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
        for info in list_episodes(run / "dataset")[0]:
            if info.stage != "eval" or len(info.policies) != 2:
                continue
            episode = load_episode(info.path)
            a, b = episode.robots["A"], episode.robots["B"]
            seconds = (a.stamp_ns[-1] - a.stamp_ns[0]) / 1e9
            key = (Path(info.policies["A"]["checkpoint"]).name, info.outcome or "?")
            travel = (float(a.position[-1, 1] - a.position[0, 1]), float(b.position[-1, 1] - b.position[0, 1]))
            found.setdefault(key, []).append((*travel, seconds))
        for (policy, outcome), rows in sorted(found.items()):
            a_y, b_y, seconds = ([row[i] for row in rows] for i in range(3))
            print(f"| {run.name} | {policy} | {outcome} | {len(rows)} | {span(a_y)} | {span(b_y)} | {span(seconds)} |")
            if policy != "pi_A1.pt" and outcome == "failure":  # the failures split: list them
                for a_travel, b_travel, _ in sorted(rows):
                    print(f"|  |  |  |  | {a_travel:.2f} | {b_travel:.2f} |  |")


if __name__ == "__main__":
    main([Path(arg) for arg in sys.argv[1:]])
