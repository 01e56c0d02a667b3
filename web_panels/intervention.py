"""Intervention panel: which dims the holder corrects (by group or one by one, before or during
an intervention), partner pauses with a countdown, and a one-line session summary readable at
a glance (stage, who holds what, the dims corrected, pauses)."""

from __future__ import annotations

import threading
from collections.abc import Callable

import viser

from server.console.facade import ConsoleView, CoreFacade
from server.protocol.layout import DIMS, GROUP_NAMES, GROUPS
from server.protocol.refusals import ControlError

from .clients import browser_client_id

GROUP_LABELS = {
    "base": "Base",
    "left_arm": "Left arm",
    "left_gripper": "Left gripper",
    "right_arm": "Right arm",
    "right_gripper": "Right gripper",
}


def describe_dims(dims: set[int]) -> str:
    """'base, left arm' for whole groups, dim names for the rest."""
    if len(dims) == len(DIMS):
        return "all dims"
    parts: list[str] = []
    rest = set(dims)
    for group in GROUP_NAMES:
        members = set(GROUPS[group])
        if members <= rest:
            parts.append(GROUP_LABELS[group].lower())
            rest -= members
    parts += [DIMS[d].name for d in sorted(rest)]
    return ", ".join(parts) if parts else "nothing"


def session_line(view: ConsoleView) -> str:
    stage = view.stage.title if view.stage else "No stage"
    holder = view.holder
    if holder is None:
        held = "nobody holds a robot"
    else:
        dims = describe_dims(set(view.correction.dims))
        if holder.robot in view.policies:  # an intervention: the correction decides who drives what
            kind = "safety override" if holder.override else "intervening"
            held = f"**{holder.operator}** holds **{holder.robot}** ({kind}), correcting {dims}"
        else:  # plain teleop: the person drives every dim; the correction waits for a policy
            kind = "safety override" if holder.override else "teleop"
            preset = "" if dims == "all dims" else f", will correct {dims} once a policy runs"
            held = f"**{holder.operator}** holds **{holder.robot}** ({kind}, all dims{preset})"
    pauses = [
        f"**{robot} paused** ({'until resumed' if left < 0 else f'{left:.1f} s left'})"
        for robot, left in sorted(view.pause_left.items())
    ]
    parts = [f"**{stage}**", held, *pauses]
    if view.estop:
        parts.insert(0, "**E-STOP**")
    return " · ".join(parts)


class InterventionPanel:
    def __init__(self, server: viser.ViserServer, console: CoreFacade) -> None:
        self.console = console
        # viser runs callbacks concurrently with each other and with the UI loop's refresh: one
        # read-modify-write of the boxes and the core at a time (re-entered by _call's refresh).
        self._edit = threading.RLock()
        gui = server.gui
        self.glance = gui.add_markdown(session_line(console.view()), order=-1)
        with gui.add_folder("Intervention", order=1.1):  # the first screen: correction groups and pauses
            gui.add_markdown("Dims the holder corrects; a deployed policy keeps the others.")
            self.groups = {group: gui.add_checkbox(GROUP_LABELS[group], initial_value=True) for group in GROUP_NAMES}
            with gui.add_folder("Single dims", expand_by_default=False):
                self.dims = [gui.add_checkbox(dim.name, initial_value=True) for dim in DIMS]
            self.pause_robot = gui.add_dropdown(
                "Pause robot", options=list(console.robots), initial_value=console.robots[-1]
            )
            self.pause_s = gui.add_number("Pause for (s, 0 = until resumed)", initial_value=1.0, min=0.0, step=0.1)
            self.pause = gui.add_button("Pause")
            self.resume = gui.add_button("Resume")
            self.message = gui.add_markdown("")
        # What the panel last showed in each box. A box whose value differs was clicked in a page
        # (viser has set it) and its callback has not run yet: refresh leaves it alone, or the
        # click would be undone before the callback reads it.
        self._shown: dict[int, bool] = {id(box): True for box in self._boxes()}
        for group, box in self.groups.items():
            box.on_update(lambda event, g=group: self._group_changed(event.client, g))
        for dim, box in zip(DIMS, self.dims, strict=True):
            box.on_update(lambda event, d=dim.index: self._dim_changed(event.client, d))
        self.pause.on_click(lambda event: self._call(self._pause, event.client))
        self.resume.on_click(lambda event: self._call(self._resume, event.client))

    def _call(self, action, client: viser.ClientHandle | None) -> None:
        try:
            action(browser_client_id(client))
            self.message.content = ""
        except ControlError as refused:
            self.message.content = f"**Refused:** {refused}"
        self.refresh()

    def _group_changed(self, client: viser.ClientHandle | None, group: str) -> None:
        members = set(GROUPS[group])
        self._box_changed(client, self.groups[group], lambda dims, on: dims | members if on else dims - members)

    def _dim_changed(self, client: viser.ClientHandle | None, dim: int) -> None:
        self._box_changed(client, self.dims[dim], lambda dims, on: dims | {dim} if on else dims - {dim})

    def _box_changed(
        self,
        client: viser.ClientHandle | None,
        box: viser.GuiCheckboxHandle,
        change: Callable[[set[int], bool], set[int]],
    ) -> None:
        if client is None:
            return  # set from the server side (refresh), not by an operator
        with self._edit:
            on = box.value
            if on == self._shown[id(box)]:
                return  # clicked back before this ran: nothing to change
            self._shown[id(box)] = on  # the click is applied (or refused, and refresh reverts it)
            self._call(lambda c: self.console.act.set_correction(c, sorted(change(self._corrected(), on))), client)

    def _pause(self, client: str) -> None:
        seconds = float(self.pause_s.value)
        self.console.act.pause(client, self.pause_robot.value, seconds if seconds > 0 else None)

    def _resume(self, client: str) -> None:
        self.console.act.resume(client, self.pause_robot.value)

    def refresh(self) -> None:
        """Checkboxes follow the core (a new holder, the API, a refused change), except one whose
        click has not been applied yet; the glance line and the pause countdown follow the session."""
        with self._edit:
            view = self.console.view()
            dims = set(view.correction.dims)
            wanted = [(box, set(GROUPS[group]) <= dims) for group, box in self.groups.items()]
            wanted += [(box, dim.index in dims) for dim, box in zip(DIMS, self.dims, strict=True)]
            for box, checked in wanted:
                showing = box.value  # read once: a click can land between two reads
                if showing != self._shown[id(box)]:
                    continue
                if showing != checked:
                    box.value = checked
                self._shown[id(box)] = checked
        text = session_line(view)
        if self.glance.content != text:
            self.glance.content = text

    def _corrected(self) -> set[int]:
        return set(self.console.view().correction.dims)

    def _boxes(self) -> list[viser.GuiCheckboxHandle]:
        return [*self.groups.values(), *self.dims]
