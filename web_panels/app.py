"""`sai-console serve`: the console service plus its viser web UI.

The web UI is handed the service's facade (server.console.facade) and nothing else: what it shows
comes from its views, what a person does goes through its actions."""

from __future__ import annotations

import logging
import threading
import time

import viser

from server.console.config import ConsoleConfig
from server.console.facade import ConsoleFacade
from server.console.service import ConsoleService

from .camera_strip import CameraStrip
from .cameras import CameraPanel
from .clients import TabCredentials, browser_client_id
from .control import ControlPanel
from .episode import EpisodePanel
from .estop import EStopPanel
from .eval import EvalPanel
from .gizmos import HandGizmos
from .health import HealthPanel
from .intervention import InterventionPanel
from .scene_view import ConsoleScene
from .stage import StagePanel
from .tab_lease import TabLease
from .teleop import TeleopPanel

log = logging.getLogger("sai.console")
SCENE_HZ = 30.0
PANEL_EVERY = 10  # panels refresh every 10th scene update (3 Hz)


class WebConsole:
    """The viser server and its panels over one console facade."""

    def __init__(self, console: ConsoleFacade, config: ConsoleConfig) -> None:
        self.console = console
        self.server = viser.ViserServer(host=config.host, port=config.port, verbose=False)
        self.server.gui.configure_theme(control_width="large")
        self.status_md = self.server.gui.add_markdown("Waiting for the robot backend's scene description ...")
        self.credentials = TabCredentials()
        core = console.core
        self.estop_panel = EStopPanel(self.server, core, self.credentials)
        self.teleop_panel = TeleopPanel(self.server, core)
        self.stage_panel = StagePanel(self.server, console, config.variation, self.credentials)
        self.eval_panel = EvalPanel(self.server, console, self.credentials)
        self.intervention_panel = InterventionPanel(self.server, core)
        self.episode_panel = EpisodePanel(self.server, console.episodes)
        self.camera_strip = CameraStrip(self.server)  # the first screen: above every control
        self.camera_panel = CameraPanel(self.server)  # every camera, folded away
        self.health_panel = HealthPanel(self.server, console.streams)
        self.control_panels: dict[str, ControlPanel] = {}
        self.scene: ConsoleScene | None = None
        self.gizmos: HandGizmos | None = None
        self._stop = threading.Event()
        self._ui_thread = threading.Thread(target=self._ui_loop, name="console-ui", daemon=True)
        self.tab_lease = TabLease(self.server, core, browser_client_id)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        client_id = browser_client_id(client)
        self.console.core.act.client_connected(client_id, "browser")
        self.control_panels[client_id] = ControlPanel(client, self.console.core, client_id, self.credentials)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        client_id = browser_client_id(client)
        self.control_panels.pop(client_id, None)
        self.credentials.forget(client_id)
        self.console.core.act.client_gone(client_id)  # a closed tab or dead browser releases its robot now

    def start(self) -> None:
        self.tab_lease.start()
        self._ui_thread.start()

    def _ensure_scene(self) -> bool:
        if self.scene is not None:
            return True
        description = self.console.description(1.0)
        if description is None:
            return False
        self.scene = ConsoleScene(self.server, description)
        self.gizmos = HandGizmos(self.server, self.scene, self.console.core, description)
        self.status_md.content = f"Task **{description.task}** from backend `{description.backend}`."
        return True

    def _ui_loop(self) -> None:
        period = 1.0 / SCENE_HZ
        count = 0
        while not self._stop.is_set():
            start = time.monotonic()
            if not self._ensure_scene():
                self._stop.wait(0.5)
                continue
            assert self.scene is not None and self.gizmos is not None
            try:
                world = self.console.world()
                self.scene.update(world.states, world.env)
                holder = self.console.core.view().holder
                self.camera_strip.refresh(world.frames, holder.robot if holder else "A")
                if count % PANEL_EVERY == 0:
                    self._refresh_panels()
            except Exception:
                log.exception("UI refresh failed")
            count += 1
            self._stop.wait(max(0.0, period - (time.monotonic() - start)))

    def _refresh_panels(self) -> None:
        assert self.gizmos is not None
        self.gizmos.refresh()
        self.estop_panel.refresh()
        self.teleop_panel.refresh()
        self.episode_panel.refresh()
        self.stage_panel.refresh()
        self.eval_panel.refresh()
        self.intervention_panel.refresh()
        for panel in list(self.control_panels.values()):
            panel.refresh()
        world = self.console.world()
        self.camera_panel.refresh(world.frames)
        self.health_panel.refresh(world)

    def close(self) -> None:
        self._stop.set()
        self.tab_lease.stop()
        if self._ui_thread.is_alive():  # its last refresh before the server stops, not after
            self._ui_thread.join(timeout=2.0)
        self.server.stop()


class ConsoleApp:
    """The console service and its web UI in one process."""

    def __init__(self, config: ConsoleConfig) -> None:
        self.config = config
        self.service = ConsoleService(config)
        self.web = WebConsole(self.service.facade, config)
        self._stop = threading.Event()

    @property
    def url(self) -> str:
        return f"http://{self.config.host}:{self.web.server.get_port()}"

    def start(self) -> None:
        self.service.start()
        self.web.start()

    def run(self) -> None:
        self.start()
        print(f"console: open {self.url}", flush=True)
        recorder = self.service.recorder
        if recorder is not None:
            print(f"console: recording to {self.config.dataset.resolve()}", flush=True)
            for report in recorder.recovered:
                print(f"console: recovered {report.summary()}", flush=True)
        if self.service.token:
            print(f"console: operator token {self.service.token}", flush=True)
        deadline = time.monotonic() + self.config.duration_s if self.config.duration_s > 0 else float("inf")
        try:
            while not self._stop.is_set() and time.monotonic() < deadline:
                self._stop.wait(0.2)
        finally:
            self.close()

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self._stop.set()
        self.web.close()
        self.service.close()
