"""Episode panel: start an episode of the chosen stage (Stage panel), stop it with an outcome and notes."""

from __future__ import annotations

from collections.abc import Callable

import viser

from datastore import channels as ch
from server.console.episodes import EpisodeControl
from server.protocol.refusals import ControlError

from .clients import browser_client_id


class EpisodePanel:
    def __init__(self, server: viser.ViserServer, episodes: EpisodeControl) -> None:
        self.episodes = episodes
        gui = server.gui
        with gui.add_folder("Episode", order=1.5):
            self.start = gui.add_button("Start episode", color="green")
            self.outcome = gui.add_dropdown("Outcome", options=ch.STOP_OUTCOMES, initial_value=ch.STOP_OUTCOMES[0])
            self.notes = gui.add_text("Notes", initial_value="")
            self.stop = gui.add_button("Stop episode")
            self.state = gui.add_markdown("No episode is recording.")
        self.message = ""
        self.start.on_click(lambda event: self._run(lambda: self._start(browser_client_id(event.client))))
        self.stop.on_click(lambda _event: self._run(self._stop))

    def _run(self, action: Callable[[], str]) -> None:
        try:
            self.message = action()
        except ControlError as refused:
            self.message = f"**Refused**: {refused}"
        self.refresh()

    def _start(self, client: str) -> str:
        index = self.episodes.start(notes=self.notes.value, client=client)
        return f"Started episode {index}."

    def _stop(self) -> str:
        result = self.episodes.stop(self.outcome.value, self.notes.value)
        self.notes.value = ""
        return f"Episode {result.index} saved ({result.outcome}, {result.duration_s:.1f} s): `{result.path.name}`."

    def refresh(self) -> None:
        state = self.episodes.state()
        if state.index:
            text = f"**Recording episode {state.index}** ({state.stage})."
        elif state.error:
            text = f"**Recording stopped**: {state.error}"
        else:
            text = "No episode is recording."
        if self.message:
            text += f"\n\n{self.message}"
        if self.state.content != text:
            self.state.content = text
