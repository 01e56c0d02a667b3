"""A lockstep participant's side of the bus (protocol section 10): the liveliness token that makes
a lockstep console wait for it, and its acks. A participant acks each tick output (the state,
executed and environment messages a backend publishes with one stamp) once it has sent what it
sends for that tick, and names in the ack what it published (the console waits for those too)."""

from __future__ import annotations

from . import messages as m
from . import topics as t
from .bus import Bus

# How long a participant waits for the next tick output. Longer than a console's --lockstep-wait-s
# (default 10 s): a lost ack or tick output is then stepped past by the console after its wait
# (logged and counted there), and costs one slow tick, not the participant's episode.
NEXT_OUTPUT_WAIT_S = 30.0


class LockstepParticipant:
    def __init__(self, bus: Bus, name: str) -> None:
        self.name = name
        self.bus = bus
        self._acks = bus.publisher(t.LOCKSTEP_ACK, participant=name)
        self._token = bus.declare_alive(t.Role.LOCKSTEP, name)
        self.last_acked_ns = -1

    def ack(self, stamp_ns: int, sent: dict[str, int] | None = None) -> None:
        """Done with the tick output stamped `stamp_ns` (and every earlier one), having published
        `sent` (key -> seq) for it."""
        header = m.Header(stamp_ns=stamp_ns, seq=self._acks.seq.next(), robot=m.ENV_ID)
        self._acks.put(m.LockstepAck(header=header, sent=sent or {}))
        self.last_acked_ns = max(self.last_acked_ns, stamp_ns)

    def close(self) -> None:
        """Leave: a console stops waiting for this participant (as it does when the process dies)."""
        self.bus.undeclare(self._token)
        self.bus.undeclare(self._acks)
