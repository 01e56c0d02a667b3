"""Eval rollouts started from the console's page: the same EvalRunner as `sai-console eval`, on
a thread of the console process and on its bus session, so it drives the console through the
operator API exactly as a headless rig does. One run at a time."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from rich.console import Console

from server.protocol.bus import Bus

from .checkpoints import checkpoints
from .config import EvalConfig
from .runner import EvalError, EvalRunner, RolloutResult

log = logging.getLogger("sai.eval")


@dataclass(frozen=True)
class EvalProgress:
    running: bool
    planned: int  # rollouts asked for
    done: tuple[RolloutResult, ...]
    current: RolloutResult | None
    checkpoints_per_rollout: int
    error: str  # why the last run stopped early, if it did

    def summary(self) -> str:
        if not self.planned:
            return "No eval run yet."
        wins = sum(r.outcome == "success" for r in self.done)
        line = f"{len(self.done)}/{self.planned} rollouts, {wins} succeeded"
        if self.current is not None:
            line += (
                f"; rollout {self.current.rollout + 1} (seed {self.current.seed}, episode {self.current.episode}):"
                f" {len(self.current.reached)}/{self.checkpoints_per_rollout} checkpoints"
            )
        if self.error:
            line += f". Stopped: {self.error}"
        elif not self.running:
            line += ". Done." if len(self.done) == self.planned else ". Stopped."
        return line


class BackgroundEval:
    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self._lock = threading.Lock()
        self._runner: EvalRunner | None = None
        self._thread: threading.Thread | None = None
        self._planned = 0
        self._error = ""

    def start(self, config: EvalConfig) -> None:
        """Start a run; raises EvalError while one is under way."""
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                raise EvalError("an eval run is already under way: stop it first")
            self._runner = EvalRunner(config, self.bus, out=Console(stderr=True))
            self._planned, self._error = len(config.seed_list()), ""
            self._thread = threading.Thread(target=self._run, args=(self._runner,), name="eval", daemon=True)
            self._thread.start()

    def _run(self, runner: EvalRunner) -> None:
        try:
            runner.run()
        except (EvalError, ValueError) as error:  # a refused call, a bad pause plan, no scene
            self._error = str(error)
        except Exception as error:  # the console keeps running whatever the runner hit
            log.exception("eval run failed")
            self._error = f"{type(error).__name__}: {error}"
        finally:
            runner.close()

    def stop(self, wait_s: float = 10.0) -> None:
        """Cancel the run: the rollout under way is recorded as aborted."""
        with self._lock:
            runner, thread = self._runner, self._thread
        if runner is not None:
            runner.cancel()
        if thread is not None:
            thread.join(wait_s)

    def progress(self) -> EvalProgress:
        with self._lock:
            runner, thread = self._runner, self._thread
        running = thread is not None and thread.is_alive()
        per_rollout = len(checkpoints(runner.task)) if runner is not None and runner.task else 0
        return EvalProgress(
            running=running,
            planned=self._planned,
            done=tuple(runner.results) if runner is not None else (),
            current=runner.current if runner is not None and running else None,
            checkpoints_per_rollout=per_rollout,
            error=self._error,
        )
