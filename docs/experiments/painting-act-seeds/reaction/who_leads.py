"""Who leads the carry when B is paused? For each paired eval rollout that reaches B's pause (at
`enter_path`): when the pause began, and how far each robot's base had gone in y from its start
by then (median over the rollouts, by A's policy). Run from the repository root with a run folder:

    .venv/bin/python docs/experiments/painting-act-seeds/reaction/who_leads.py RUN_DIR
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode, load_events
from server.eval.proposals import pause_windows


def main(root: Path) -> None:
    rows: dict[str, list[tuple[float, float, float]]] = {}
    for info in list_episodes(root / "dataset")[0]:
        if info.stage != "eval" or len(info.policies) != 2:
            continue
        windows = pause_windows(load_events(info.path))
        if not windows:
            continue
        episode = load_episode(info.path)
        a, b = episode.robots["A"], episode.robots["B"]
        at = int(np.searchsorted(a.stamp_ns, windows[0][1]))
        since_s = (windows[0][1] - info.start_ns) / 1e9
        gone = (float(a.position[at, 1] - a.position[0, 1]), float(b.position[at, 1] - b.position[0, 1]))
        rows.setdefault(Path(info.policies["A"]["checkpoint"]).name, []).append((since_s, *gone))
    print("| A's policy | rollouts paused | pause began (s) | A's base gone (m) | B's base gone (m) |")
    print("|---|---|---|---|---|")
    for policy, found in sorted(rows.items()):
        since, a_gone, b_gone = np.median(np.array(found), axis=0)
        print(f"| {policy} | {len(found)} | {since:.1f} | {a_gone:+.3f} | {b_gone:+.3f} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
