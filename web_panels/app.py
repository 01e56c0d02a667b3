"""`sai-console serve`: the console node plus its viser web UI."""

from __future__ import annotations

import ipaddress
import logging
import secrets
import threading
import time

import viser

from datastore.recorder import Recorder
from server.console.config import ConsoleConfig
from server.console.core import ConsoleCore
from server.console.lockstep import LockstepClock
from server.console.node import ConsoleNode
from server.eval.background import BackgroundEval
from server.teleop.inputs import ReplayInput

from .cameras import CameraPanel
from .clients import browser_client_id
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


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def operator_token(config: ConsoleConfig) -> str | None:
    """Off loopback, taking control needs a token: the user's, or one made and printed now."""
    if config.token:
        return config.token
    if is_loopback(config.host):
        return None
    return secrets.token_urlsafe(9)


class ConsoleApp:
    def __init__(self, config: ConsoleConfig) -> None:
        self.config = config
        self.token = operator_token(config)
        self.clock = LockstepClock() if config.lockstep else None
        clock = self.clock.seconds if self.clock is not None else time.monotonic
        self.core = ConsoleCore(token=self.token, control_hz=config.control_hz, clock=clock)
        for path in config.replay:
            self.core.add_replay(ReplayInput.load(path))
        self.recorder = (
            Recorder(config.dataset, {"console": config.name, "backend": config.backend}) if config.record else None
        )
        self.node = ConsoleNode(config, self.core, self.recorder, self.clock)
        self.server = viser.ViserServer(host=config.host, port=config.port, verbose=False)
        self.server.gui.configure_theme(control_width="large")
        self.status_md = self.server.gui.add_markdown("Waiting for the robot backend's scene description ...")
        self.estop_panel = EStopPanel(self.server, self.core, self._credentials_of)
        self.teleop_panel = TeleopPanel(self.server, self.core)
        self.stage_panel = StagePanel(
            self.server, self.core, self.node.episodes, self.node.deployer, config.variation, self._token_of
        )
        self.background_eval = BackgroundEval(self.node.bus)
        self.eval_panel = EvalPanel(
            self.server, self.background_eval, self.node.deployer, (config.name, config.backend), self._token_of
        )
        self.intervention_panel = InterventionPanel(self.server, self.core)
        self.episode_panel = EpisodePanel(self.server, self.node.episodes)
        self.camera_panel = CameraPanel(self.server)
        self.health_panel = HealthPanel(self.server, self.node.monitor, self.node.bus)
        self.control_panels: dict[str, ControlPanel] = {}
        self.scene: ConsoleScene | None = None
        self.gizmos: HandGizmos | None = None
        self._stop = threading.Event()
        self.tab_lease = TabLease(self.server, self.core, browser_client_id)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    @property
    def url(self) -> str:
        return f"http://{self.config.host}:{self.server.get_port()}"

    def _on_connect(self, client: viser.ClientHandle) -> None:
        client_id = browser_client_id(client)
        self.core.client_connected(client_id, "browser")
        self.control_panels[client_id] = ControlPanel(client, self.core, client_id, self.token is not None)

    def _token_of(self, client_id: str) -> str:
        """The operator token typed into that tab's Control panel ("" when none is needed)."""
        panel = self.control_panels.get(client_id)
        return panel.token.value if panel is not None else ""

    def _credentials_of(self, client_id: str) -> tuple[str, str]:
        """The operator token and name typed into that tab's Control panel."""
        panel = self.control_panels.get(client_id)
        return (panel.token.value, panel.operator.value) if panel is not None else ("", "")

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        client_id = browser_client_id(client)
        self.control_panels.pop(client_id, None)
        self.core.client_gone(client_id)  # a closed tab or dead browser releases its robot now

    def start(self) -> None:
        self.node.start()
        self.tab_lease.start()
        threading.Thread(target=self._ui_loop, name="console-ui", daemon=True).start()

    def _ensure_scene(self) -> bool:
        if self.scene is not None:
            return True
        description = self.node.description(timeout_s=1.0)
        if description is None:
            return False
        self.scene = ConsoleScene(self.server, description)
        if self.recorder is not None:
            self.recorder.model = description
        self.node.episodes.task = description.task
        self.gizmos = HandGizmos(self.server, self.scene, self.core, description)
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
                self.scene.update(dict(self.node.states), self.node.env)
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
        self.camera_panel.refresh(dict(self.node.frames))
        self.health_panel.refresh(dict(self.node.states), self.node.backend_status)

    def run(self) -> None:
        self.start()
        print(f"console: open {self.url}", flush=True)
        if self.recorder is not None:
            print(f"console: recording to {self.config.dataset.resolve()}", flush=True)
            for report in self.recorder.recovered:
                print(f"console: recovered {report.summary()}", flush=True)
        if self.token:
            print(f"console: operator token {self.token}", flush=True)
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
        self.background_eval.stop()
        self.tab_lease.stop()
        self.node.close()
        self.server.stop()
