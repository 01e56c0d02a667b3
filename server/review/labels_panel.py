"""Labelling panel: outcome, the task's phase checkpoints, yield/wait opportunities, notes.
Starts from the proposals merged with saved labels; Save writes only the labels file beside the
episode (datastore/labels.py), never the recording. Besides the recorded partner pauses, a
reviewer can mark an opportunity at the cursor (the partner delayed or out of phase by itself)."""

from __future__ import annotations

from collections.abc import Callable

import viser

from datastore import channels as ch
from datastore.labels import HUMAN, REVIEWER, CheckpointLabel, EpisodeLabels, YieldLabel, save_labels
from server.eval.checkpoints import TASK_CHECKPOINTS, checkpoints
from server.protocol.layout import ROBOT_IDS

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
        self._yield_handles: dict[
            int, list[viser.GuiCheckboxHandle | viser.GuiButtonHandle]
        ] = {}  # opportunity -> its controls
        self.folder = server.gui.add_folder("Labels", order=3)
        with self.folder:
            self.outcome = server.gui.add_dropdown("Outcome", options=[RECORDED, *ch.OUTCOMES], initial_value=RECORDED)
            self.notes = server.gui.add_text("Notes", initial_value="")
            self.labeller = server.gui.add_text("Labeller", initial_value="")
            # A yield opportunity of the reviewer's own, at the cursor (the partner delayed by itself).
            self.yielder = server.gui.add_dropdown("Expected to yield", options=ROBOT_IDS, initial_value="A")
            self.delay_s = server.gui.add_number("Partner delayed (s)", initial_value=1.0, min=0.1, step=0.1)
            self.mark = server.gui.add_button("Mark yield opportunity at cursor")
            self.save = server.gui.add_button("Save labels", color="green")
            self.message = server.gui.add_markdown("")
        self.save.on_click(lambda _event: self._save())
        self.mark.on_click(self._on_mark)

    def show(self, timeline: EpisodeTimeline, labels: EpisodeLabels) -> None:
        """Controls for this episode's task, filled from `labels` (proposals merged with saved ones)."""
        for handle in self._handles:
            handle.remove()
        self._handles, self._checkpoints = [], []
        for handles in self._yield_handles.values():
            for handle in handles:
                handle.remove()
        self._yields, self._yield_handles = [], {}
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
            self._add_yield(opportunity)
        self.message.content = f"Proposals from the recording, and saved labels, for episode {timeline.info.index}."

    def _add_yield(self, opportunity: YieldLabel) -> None:
        gui = self.server.gui
        number = opportunity.opportunity
        why = "marked" if opportunity.trigger == REVIEWER else "pause"
        with self.folder:
            box = gui.add_checkbox(
                f"Yield {number} ({why}): {opportunity.robot} at {opportunity.start_s:.1f} s correct",
                initial_value=opportunity.correct,
            )
            handles: list[viser.GuiCheckboxHandle | viser.GuiButtonHandle] = [box]
            if opportunity.trigger == REVIEWER:  # a recorded pause stays an opportunity; a mark can go
                remove = gui.add_button(f"Yield {number}: remove")
                remove.on_click(lambda _event: self.remove_opportunity(number))
                handles.append(remove)
        self._yields.append((opportunity, box))
        self._yield_handles[number] = handles

    def _on_mark(self, _event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        self.mark_opportunity()

    def mark_opportunity(self) -> YieldLabel | None:
        """A reviewer's opportunity from the cursor for the chosen delay, numbered after the others."""
        if self.timeline is None:
            self.message.content = "**Open an episode first.**"
            return None
        start = round(self.cursor(), 2)
        number = max((y.opportunity for y, _ in self._yields), default=0) + 1
        end = round(min(start + float(self.delay_s.value), self.timeline.duration_s), 2)
        opportunity = YieldLabel(number, str(self.yielder.value), start, max(end, start), False, HUMAN, REVIEWER)
        self._add_yield(opportunity)
        self.message.content = f"Marked yield opportunity {number}: tick it if {opportunity.robot} yielded, then save."
        return opportunity

    def remove_opportunity(self, number: int) -> None:
        for handle in self._yield_handles.pop(number, []):
            handle.remove()
        self._yields = [(y, box) for y, box in self._yields if y.opportunity != number]

    def _at_cursor(self, number: viser.GuiNumberHandle, reached: viser.GuiCheckboxHandle) -> None:
        number.value = round(self.cursor(), 2)
        reached.value = True

    def labels(self) -> EpisodeLabels:
        checkpoint_labels = [
            CheckpointLabel(i, name, reached.value, synced.value and reached.value, float(when.value), HUMAN)
            for i, (name, reached, synced, when) in enumerate(self._checkpoints, start=1)
        ]
        yield_labels = [
            YieldLabel(y.opportunity, y.robot, y.start_s, y.end_s, box.value, HUMAN, y.trigger)
            for y, box in self._yields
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
