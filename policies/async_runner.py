"""Inference off the control loop: the loop submits its newest observation and collects finished
chunks; it never waits for a forward pass. A one-slot mailbox: if the model is still busy when
a newer observation comes, the older waiting one is replaced (only the newest is worth
answering). Latency and failures are counted, never raised into the loop."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .interface import Observation, Policy, check_chunk

log = logging.getLogger("sai.policy")


@dataclass(frozen=True)
class Prediction:
    tick: int  # the observation's tick: row 0 of `chunk` is for it
    chunk: np.ndarray
    latency_s: float
    stamp_ns: int  # source stamp of the observation answered, when the caller gave one


class AsyncPolicyRunner:
    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self._lock = threading.Condition()
        self._pending: tuple[Observation, int] | None = None
        self._done: deque[Prediction] = deque()
        self._stop = False
        self.latencies_s: deque[float] = deque(maxlen=1000)
        self.replaced = 0  # observations superseded before the model got to them
        self.failures = 0
        self.last_error = ""
        self._generation = 0  # bumped by restart(): answers of an older generation are dropped
        self._reset_pending = False
        self._reset_seed = 0  # the deployment's, for the policy's reset
        self._thread = threading.Thread(target=self._run, name="policy-inference", daemon=True)
        self._thread.start()

    def submit(self, observation: Observation, stamp_ns: int = 0) -> None:
        with self._lock:
            if self._pending is not None:
                self.replaced += 1
            self._pending = (observation, stamp_ns)
            self._lock.notify()

    def poll(self) -> list[Prediction]:
        with self._lock:
            done = list(self._done)
            self._done.clear()
            return done

    def restart(self, reset_policy: bool = True, seed: int = 0) -> None:
        """Start afresh: discard what is waiting or being computed (an answer still being
        computed is dropped) and, with `reset_policy`, reset the policy on the inference thread
        before its next prediction (never while one runs)."""
        with self._lock:
            self._pending = None
            self._done.clear()
            self._generation += 1
            self._reset_pending = self._reset_pending or reset_policy
            if reset_policy:
                self._reset_seed = seed

    def close(self) -> None:
        with self._lock:
            self._stop = True
            self._lock.notify()
        self._thread.join(timeout=10.0)

    def _run(self) -> None:
        while True:
            with self._lock:
                while self._pending is None and not self._stop:
                    self._lock.wait()
                if self._stop:
                    return
                assert self._pending is not None
                observation, stamp_ns = self._pending
                self._pending = None
                generation = self._generation
                reset, self._reset_pending = self._reset_pending, False
            prediction = self._answer(observation, stamp_ns, reset)
            with self._lock:
                if prediction is not None and generation == self._generation:
                    self._done.append(prediction)

    def predict_now(self, observation: Observation, stamp_ns: int = 0) -> Prediction | None:
        """Lockstep: answer on the caller's thread (the tick waits for the model), after any
        reset a restart() asked for. None when the model failed (counted)."""
        with self._lock:
            reset, self._reset_pending = self._reset_pending, False
        return self._answer(observation, stamp_ns, reset)

    def _answer(self, observation: Observation, stamp_ns: int, reset: bool) -> Prediction | None:
        started = time.perf_counter()
        try:
            if reset:
                self.policy.reset(self._reset_seed)
            chunk = check_chunk(self.policy.predict(observation), self.policy.chunk)
        except Exception as error:
            self.failures += 1
            self.last_error = f"{type(error).__name__}: {error}"
            log.exception("policy inference failed")
            return None
        latency = time.perf_counter() - started
        self.latencies_s.append(latency)
        return Prediction(observation.tick, chunk, latency, stamp_ns)
