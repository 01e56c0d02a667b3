"""The console's side of lockstep (protocol section 10): it drives a --lockstep backend tick by
tick. For each tick output the backend publishes, it waits until the robots' messages of that
output are in, every joined lockstep participant (policy nodes, scripted operators, eval
runners: whoever holds a sai/v1/alive/lockstep/<name> token and has acked once) has acked its
stamp, and the messages those acks name have arrived; then it ticks the core on the simulated
clock, sends the commands, and steps the backend once they have arrived. Nothing runs on the
wall clock, so a rollout repeated with the same seed and inputs repeats exactly."""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections.abc import Callable

import msgspec

from datastore.recorder import Recorder
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus

log = logging.getLogger("sai.console")
PARTICIPANT_PREFIX = t.liveliness_key(t.Role.LOCKSTEP, "")
NO_OUTPUT_STEP_S = 0.5  # no tick output yet (a backend that has not stepped): step it once
SLOW_TICK_S = 2.0  # a tick waiting this long says what for (in the log)


class LockstepClock:
    """The simulated time of the tick output being answered: the core's clock and the console's
    stamps in a lockstep session."""

    def __init__(self) -> None:
        self.stamp_ns = 0

    def seconds(self) -> float:
        return self.stamp_ns / 1e9


class LockstepBarrier:
    """Tick outputs seen, participants alive and their acks; next_output() blocks until an
    output is fully answered."""

    def __init__(self, bus: Bus, wait_s: float) -> None:
        self.bus = bus
        self.wait_s = wait_s
        self._cond = threading.Condition()
        self.participants: set[str] = set()
        self._acked: dict[str, m.LockstepAck] = {}  # participant -> its newest ack
        self._received: dict[str, int] = {}  # key -> newest seq received on it (proposals, teleop)
        self._output: tuple[int, int] | None = None  # (env seq, stamp) of the newest tick output
        self.timeouts: dict[str, int] = {}  # participant -> ticks stepped without its ack

    def start(self) -> None:
        self.bus.watch_alive(t.liveliness_wildcard(t.Role.LOCKSTEP), self._on_alive)
        self.bus.subscribe(t.LOCKSTEP_ACK, self._on_ack, key=t.LOCKSTEP_ACK.wildcard())

    def _on_alive(self, key: str, alive: bool) -> None:
        name = key.removeprefix(PARTICIPANT_PREFIX)
        with self._cond:
            if alive:
                self.participants.add(name)
            else:
                self.participants.discard(name)
                self._acked.pop(name, None)
            self._cond.notify_all()

    def _on_ack(self, ack: m.LockstepAck, key: str) -> None:
        name = key.split("/")[-2]
        with self._cond:
            newest = self._acked.get(name)
            if newest is None or ack.header.stamp_ns >= newest.header.stamp_ns:
                self._acked[name] = ack
            self._cond.notify_all()

    def received(self, key: str, seq: int) -> None:
        """A message an ack may name has been taken in (the core has it)."""
        with self._cond:
            self._received[key] = max(self._received.get(key, -1), seq)
            self._cond.notify_all()

    def on_output(self, env: m.EnvState) -> None:
        """The environment state closes a tick output (the backend publishes it last)."""
        with self._cond:
            self._output = (env.header.seq, env.header.stamp_ns)
            self._cond.notify_all()

    def joined(self) -> list[str]:
        """Participants waited for: alive, and acked once. A participant that has not acked yet
        may never have seen an output (it came up while the console waited): it joins with its
        first ack, and from then on no tick passes without it."""
        with self._cond:
            return sorted(p for p in self.participants if p in self._acked)

    def output_after(self, seq: int | None) -> bool:
        """A tick output newer than the one with env seq `seq` has come."""
        with self._cond:
            return self._output is not None and self._output[0] != seq

    def missing(self, stamp_ns: int) -> list[str]:
        """Joined participants that have not acked `stamp_ns`, or whose ack names a message not
        in yet."""
        joined = (p for p in self.participants if p in self._acked)
        return [name for name in sorted(joined) if not self._done(name, stamp_ns)]

    def _newest_ack_ns(self) -> int:
        return max((ack.header.stamp_ns for ack in self._acked.values()), default=-1)

    def _done(self, name: str, stamp_ns: int) -> bool:
        ack = self._acked[name]
        if ack.header.stamp_ns < stamp_ns:
            return False
        return all(self._received.get(key, -1) >= seq for key, seq in ack.sent.items())

    def next_output(
        self,
        after_seq: int | None,
        stop: threading.Event,
        step: Callable[[], object],
        states_in: Callable[[int], bool],
    ) -> tuple[int, int] | None:
        """(env seq, stamp) of the newest tick output after `after_seq`, once the console has its
        robots' states of it (`states_in`) and every participant has acked it (a reset's output
        replaces one still waited on); None when stopping. A
        participant that has not acked within wait_s is counted and not waited for this tick:
        the core then holds what has no fresh input, on the simulated clock."""
        started = time.monotonic()
        waited_on: int | None = None
        warned = False
        while not stop.is_set():
            with self._cond:
                output = self._output
                if output is None or output[0] == after_seq:
                    self._cond.wait(0.05)
                    if self._output is None and time.monotonic() - started > NO_OUTPUT_STEP_S:
                        started = time.monotonic()
                        step()  # no output yet: a fresh lockstep backend publishes only when stepped
                    continue
                if output[0] != waited_on:
                    waited_on, started, warned = output[0], time.monotonic(), False
                if self._newest_ack_ns() > output[1]:
                    self._cond.wait(0.05)  # a participant has seen a newer output than this: wait for it
                    continue
                missing = self.missing(output[1])
                if not states_in(output[1]):
                    missing.append("the robots' tick output")
                if not missing:
                    return output
                waited_s = time.monotonic() - started
                if waited_s < self.wait_s:
                    if waited_s > SLOW_TICK_S and not warned:
                        warned = True
                        log.info("lockstep: tick %d waits for %s", output[1], ", ".join(missing))
                    self._cond.wait(0.05)
                    continue
            for name in missing:  # the states' entry too: counted alike
                self.timeouts[name] = self.timeouts.get(name, 0) + 1
            log.warning("lockstep: no ack from %s within %g s; stepping without", ", ".join(missing), self.wait_s)
            return output
        return None


class TickRecorder:
    """Lockstep recording of what the backend publishes per tick (states, torques, executed
    commands, the environment) and of the proposals answering it. Messages come in any order and
    at any time relative to an operator's episode_start, so they are held until the console ticks
    their output and then written, in stamp order, into the episode open at that tick. An
    episode's first tick output is the first the console ticks after it opened (normally the
    reset's), whatever had arrived by then: the recording does not depend on delivery timing."""

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder
        self._lock = threading.Lock()
        self._held: list[tuple[int, int, str, msgspec.Struct]] = []  # heap of (stamp, arrival, topic, message)
        self._arrivals = 0
        self._first: tuple[int, int] | None = None  # (episode index, stamp of its first tick output)

    def hold(self, topic: str, message: msgspec.Struct, stamp_ns: int) -> None:
        with self._lock:
            self._arrivals += 1
            heapq.heappush(self._held, (stamp_ns, self._arrivals, topic, message))

    def tick(self, stamp_ns: int) -> None:
        """The console ticks the output stamped `stamp_ns`: write what is held up to it."""
        index = self.recorder.episode_index
        if index is not None and (self._first is None or self._first[0] != index):
            self._first = (index, stamp_ns)
        with self._lock:
            due = []
            while self._held and self._held[0][0] <= stamp_ns:
                due.append(heapq.heappop(self._held))
        if index is None or self._first is None:
            return
        for stamp, _, topic, message in due:
            if stamp >= self._first[1]:
                self.recorder.record(topic, message, stamp)
