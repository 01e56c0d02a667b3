"""The held robot's input source: the browser (default), a teleop device on the bus, or a
command-file replay. Each holder picks their own; only the chosen one drives."""

from __future__ import annotations

import numpy as np

from server.protocol.refusals import ControlError

from .inputs import BrowserInput, BusDeviceInput, ReplayInput

BROWSER = "browser"


class InputSources:
    def __init__(self) -> None:
        self.source = BROWSER
        self.browser = BrowserInput()
        self.devices: dict[str, BusDeviceInput] = {}
        self.replays: dict[str, ReplayInput] = {}

    def known(self) -> list[str]:
        return [BROWSER, *(f"bus:{d}" for d in sorted(self.devices)), *(f"replay:{r}" for r in sorted(self.replays))]

    def select(self, source: str, now: float) -> None:
        if source == BROWSER:
            pass
        elif source.startswith("bus:") and len(source) > 4:
            self.devices.setdefault(source[4:], BusDeviceInput(source[4:]))
        elif source.startswith("replay:") and source[7:] in self.replays:
            self.replays[source[7:]].start(now)
        else:
            raise ControlError("unknown_source", f"{source!r}; known: {', '.join(self.known())}")
        self.source = source

    def offer_device(self, device: str, action: np.ndarray, now: float, for_holder: bool) -> None:
        """A device's command counts only when it is for the held robot (it may become the source)."""
        entry = self.devices.setdefault(device, BusDeviceInput(device))
        if for_holder:
            entry.offer(action, now)

    def forget_devices(self) -> None:
        """Input from before an e-stop never counts after it."""
        for device in self.devices.values():
            device.forget()

    def rewind_replays(self) -> None:
        for replay in self.replays.values():
            replay.started_s = None

    def current(self) -> BrowserInput | BusDeviceInput | ReplayInput:
        if self.source.startswith("bus:"):
            return self.devices[self.source[4:]]
        if self.source.startswith("replay:"):
            return self.replays[self.source[7:]]
        return self.browser

    def fresh(self, now: float) -> bool:
        source = self.current()
        return True if isinstance(source, BrowserInput) else source.fresh(now)
