"""The Intervention panel's checkboxes against the console core, with the interleavings a page
and the UI loop can produce (the browser tests click through the page itself; these place the
UI loop's refresh between a click and its callback, which a page cannot do on purpose)."""

from __future__ import annotations

from collections.abc import Iterator
from types import SimpleNamespace

import numpy as np
import pytest
import viser
from viser._gui_handles import GuiEvent

from server.console.core import ConsoleCore
from server.console.facade import CoreFacade
from server.experiment.processes import free_port
from server.protocol.layout import ACTION_DIM, BASE, GROUPS
from web_panels.intervention import InterventionPanel

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime

HOLDER_TAB = SimpleNamespace(client_id=7)  # a page's tab as viser names it in a callback's event
OTHER_TAB = SimpleNamespace(client_id=8)


@pytest.fixture
def panel() -> Iterator[InterventionPanel]:
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    core = ConsoleCore()
    for robot in ("A", "B"):
        core.robot_online(robot, True)
        core.update_state(robot, np.zeros(ACTION_DIM))
    for tab in (HOLDER_TAB, OTHER_TAB):
        core.client_connected(f"browser:{tab.client_id}", "browser")
    core.take_control("browser:7", "A", "Hedy")
    try:
        yield InterventionPanel(server, CoreFacade(core))
    finally:
        server.stop()


def click(box: viser.GuiCheckboxHandle, tab: SimpleNamespace, refresh_first: InterventionPanel | None = None) -> None:
    """What viser does with a tab's click: its event loop sets the value, then its thread pool
    runs the box's callbacks; `refresh_first` runs the UI loop's refresh in between."""
    box._impl.value = not box._impl.value
    if refresh_first is not None:
        refresh_first.refresh()
    for callback in box._impl.update_cb:
        callback(GuiEvent(tab, tab.client_id, box))  # type: ignore[arg-type]


def corrected(panel: InterventionPanel) -> set[int]:
    return {int(d) for d in np.flatnonzero(panel.console.view().correction)}


def test_a_click_is_not_undone_by_a_refresh_before_its_callback(panel: InterventionPanel) -> None:
    for group in ("left_arm", "left_gripper", "right_arm", "right_gripper"):
        click(panel.groups[group], HOLDER_TAB, refresh_first=panel)
        assert panel.groups[group].value is False, f"{group}: the refresh undid the click"
    assert corrected(panel) == set(BASE)
    panel.refresh()
    assert [box.value for box in panel.groups.values()] == [True, False, False, False, False]
    assert [box.value for box in panel.dims] == [d in BASE for d in range(ACTION_DIM)]


def test_a_refused_click_and_a_change_from_elsewhere_show_what_the_core_has(panel: InterventionPanel) -> None:
    click(panel.groups["base"], OTHER_TAB)  # not the holder: refused
    assert corrected(panel) == set(range(ACTION_DIM))
    assert panel.groups["base"].value is True and "Refused" in panel.message.content

    panel.console.act.set_correction("browser:7", list(GROUPS["left_arm"]))  # the operator API, say
    panel.refresh()
    assert [box.value for box in panel.groups.values()] == [False, True, False, False, False]

    # Clicked twice before either callback ran: back where it was, and nothing changes.
    box = panel.groups["base"]
    box._impl.value = True
    box._impl.value = False
    for _ in range(2):
        for callback in box._impl.update_cb:
            callback(GuiEvent(HOLDER_TAB, 7, box))  # type: ignore[arg-type]
    assert corrected(panel) == set(GROUPS["left_arm"])
