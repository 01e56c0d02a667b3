"""Labelling panel: outcome, the task's phase checkpoints, yield/wait opportunities, notes.
Starts from the proposals merged with saved labels; Save writes only the labels file beside the
episode (datastore/labels.py), never the recording."""

from __future__ import annotations

from collections.abc import Callable

import viser

from datastore import channels as ch
from datastore.labels import HUMAN, CheckpointLabel, EpisodeLabels, YieldLabel, save_labels
from server.eval.checkpoints import TASK_CHECKPOINTS, checkpoints

from .timeline import EpisodeTimeline

RECORDED = "(as recorded)"


class LabelsPanel:
    def __init__(self, server: viser.ViserServer, cursor: Callable[[], float]) -> None:
        self.server = server
        self.cursor = cursor
        self.timeline: EpisodeTimeline | None = None
        self._handles: list[viser.GuiInputHandle] = []
        self._checkpoints: list[
            tuple[str, viser.GuiCheckboxHandle, viser.GuiCheckboxHandle, viser.GuiNumberHandle]
        ] = []
        self._yields: list[tuple[YieldLabel, viser.GuiCheckboxHandle]] = []
        self.folder = server.gui.add_folder("Labels", order=3)
        with self.folder:
            self.outcome = server.gui.add_dropdown("Outcome", options=[RECORDED, *ch.OUTCOMES], initial_value=RECORDED)
            self.notes = server.gui.add_text("Notes", initial_value="")
            self.labeller = server.gui.add_text("Labeller", initial_value="")
            self.save = server.gui.add_button("Save labels", color="green")
            self.message = server.gui.add_markdown("")
        self.save.on_click(lambda _event: self._save())

    def show(self, timeline: EpisodeTimeline, labels: EpisodeLabels) -> None:
        """Controls for this episode's task, filled from `labels` (proposals merged with saved ones)."""
        for handle in self._handles:
            handle.remove()
        self._handles, self._checkpoints, self._yields = [], [], []
        self.timeline = timeline
        gui = self.server.gui
        self.outcome.value = labels.outcome or RECORDED
        self.notes.value = labels.notes
        by_index = {c.index: c for c in labels.checkpoints}
        task_checkpoints = checkpoints(timeline.info.task) if timeline.info.task in TASK_CHECKPOINTS else ()
        with self.folder:
            for index, checkpoint in enumerate(task_checkpoints, start=1):
                label = by_index.get(index)
                reached = gui.add_checkbox(
                    f"{index}. {checkpoint.name} reached", initial_value=bool(label and label.reached)
                )
                synced = gui.add_checkbox(f"{index}. in sync", initial_value=bool(label and label.synced))
                when = gui.add_number(
                    f"{index}. at (s)", initial_value=round(label.time_s, 2) if label else -1.0, step=0.01
                )
                at_cursor = gui.add_button(f"{index}. at cursor")
                at_cursor.on_click(lambda _event, number=when, box=reached: self._at_cursor(number, box))
                self._checkpoints.append((checkpoint.name, reached, synced, when))
                self._handles += [reached, synced, when, at_cursor]
            for opportunity in labels.yields:
                box = gui.add_checkbox(
                    f"Yield {opportunity.opportunity}: {opportunity.robot} at {opportunity.start_s:.1f} s correct",
                    initial_value=opportunity.correct,
                )
                self._yields.append((opportunity, box))
                self._handles.append(box)
        self.message.content = f"Proposals from the recording, and saved labels, for episode {timeline.info.index}."

    def _at_cursor(self, number: viser.GuiNumberHandle, reached: viser.GuiCheckboxHandle) -> None:
        number.value = round(self.cursor(), 2)
        reached.value = True

    def labels(self) -> EpisodeLabels:
        checkpoint_labels = [
            CheckpointLabel(i, name, reached.value, synced.value and reached.value, float(when.value), HUMAN)
            for i, (name, reached, synced, when) in enumerate(self._checkpoints, start=1)
        ]
        yield_labels = [
            YieldLabel(y.opportunity, y.robot, y.start_s, y.end_s, box.value, HUMAN) for y, box in self._yields
        ]
        return EpisodeLabels(
            outcome="" if self.outcome.value == RECORDED else self.outcome.value,
            checkpoints=checkpoint_labels,
            yields=yield_labels,
            notes=self.notes.value,
            labeller=self.labeller.value,
        )

    def _save(self) -> None:
        if self.timeline is None:
            self.message.content = "**Open an episode first.**"
            return
        try:
            path = save_labels(self.timeline.path, self.labels())
        except (ValueError, OSError) as error:
            self.message.content = f"**Not saved:** {error}"
            return
        self.message.content = f"Saved `{path.name}`."
