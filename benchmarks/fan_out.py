"""An experiment's eval step fanned out over simulator stacks (`experiment --backends N`).

The scripted pair's painting eval (ROLLOUTS rollouts, lockstep) runs through `sai-console
experiment --only "eval scripted"` with one stack (the baseline, in the same run) and with two,
REPEATS times each, alternating, each in a fresh folder. Timed: the whole step, the stacks'
start included. Medians and the ratio to the baseline are printed, with the recorded episodes
compared: in lockstep both record the same actions.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.experiment.config import ExperimentConfig
from server.experiment.run import Experiment

ROLLOUTS = 8
REPEATS = 2
BACKENDS = (1, 2)


def _eval(out: Path, backends: int) -> float:
    config = ExperimentConfig(
        out=out, preset="tiny", lockstep=True, backends=backends, rollouts=ROLLOUTS, only=["eval scripted"]
    )
    experiment = Experiment(config, out=Console(stderr=True, quiet=True))
    experiment.report = dict  # type: ignore[method-assign]  # only the step is timed
    started = time.perf_counter()
    experiment.run()
    return time.perf_counter() - started


def _actions(out: Path) -> dict[int, np.ndarray]:
    infos, _ = list_episodes(out / "dataset")
    return {int(info.meta["seed"]): load_episode(info.path).robots["A"].action for info in infos}


def run() -> None:
    print(f"fan-out: painting, scripted pair, {ROLLOUTS} rollouts in lockstep, {REPEATS} runs per setting")
    seconds: dict[int, list[float]] = {n: [] for n in BACKENDS}
    with tempfile.TemporaryDirectory() as tmp:
        recorded: dict[int, dict[int, np.ndarray]] = {}
        for repeat in range(REPEATS):
            for n in BACKENDS:
                out = Path(tmp) / f"{n}-{repeat}"
                seconds[n].append(_eval(out, n))
                recorded[n] = _actions(out)
                print(f"  backends {n}, run {repeat + 1}: {seconds[n][-1]:.1f} s")
        same = all(np.array_equal(recorded[BACKENDS[0]][s], recorded[n][s]) for n in BACKENDS for s in recorded[n])
    base = statistics.median(seconds[BACKENDS[0]])
    for n in BACKENDS:
        median = statistics.median(seconds[n])
        rate = ROLLOUTS / median * 60
        print(f"  backends {n}: median {median:.1f} s ({rate:.1f} rollouts/min), {base / median:.2f}x")
    print(f"  recorded actions the same for every seed: {'yes' if same else 'NO'}")
