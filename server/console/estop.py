"""Where the e-stop latches: once engaged it stays engaged until a reset, and a reset by itself
restarts nothing (IEC 60204-1). Engaging it stops both robots, ends whoever held control and
every policy deployment (ConsoleCore.estop_all), so motion after a reset needs a fresh
take_control or run_policy."""

from __future__ import annotations

from server.protocol.refusals import ControlError


class EStopLatch:
    def __init__(self) -> None:
        self.engaged = False

    def engage(self) -> bool:
        """Latch; True if it was not latched already."""
        newly = not self.engaged
        self.engaged = True
        return newly

    def reset(self) -> bool:
        """Unlatch; True if it was latched."""
        was = self.engaged
        self.engaged = False
        return was

    def refuse_while_engaged(self, what: str) -> None:
        if self.engaged:
            raise ControlError("estopped", f"the emergency stop is engaged; reset it before you {what}")
