"""Stage panel: choose the collection stage, deploy policy nodes on robots, and (Stage 2) set the
deployment variation of robot A's policy. Calls the same EpisodeControl and PolicyDeployer as
the operator API."""

from __future__ import annotations

import viser

from server.console.config import VariationBounds
from server.console.facade import ConsoleFacade
from server.protocol import messages as m
from server.protocol.refusals import ControlError
from server.protocol.stages import STAGES

from .clients import TabCredentials, browser_client_id

NO_NODE: str = "(no policy node on the bus)"


def offer_nodes(dropdown: viser.GuiDropdownHandle[str], nodes: list[str]) -> None:
    """The policy nodes on the bus as the dropdown's options (a placeholder when there are none),
    sent to the page only when they changed (the panels refresh several times a second)."""
    options = nodes or [NO_NODE]
    if tuple(options) != tuple(dropdown.options):
        dropdown.options = options


class StagePanel:
    def __init__(
        self,
        server: viser.ViserServer,
        console: ConsoleFacade,
        bounds: VariationBounds,
        credentials: TabCredentials,
    ) -> None:
        self.console = console.core
        self.credentials = credentials  # the operator token each tab typed, for a console that needs one
        self.episodes = console.episodes
        self.deployer = console.deployer
        gui = server.gui
        with gui.add_folder("Stage", order=1.2):
            self.stages = gui.add_button_group("Stage", options=list(STAGES))
            stage1 = STAGES["stage1"]
            self.stage1_robot = gui.add_dropdown(
                "Stage 1 teleoperates",
                options=list(stage1.teleoperable),
                initial_value=stage1.teleoperated,
                hint="B: demonstrate robot B, with the compliant partner standing in for A",
            )
            self.summary = gui.add_markdown("No stage chosen: free driving, no episodes.")
            self.robot = gui.add_dropdown(
                "Policy robot", options=list(console.core.robots), initial_value=console.core.robots[0]
            )
            self.node = gui.add_dropdown("Policy node", options=[str(NO_NODE)], initial_value=str(NO_NODE))
            # Stage 2's deployment variation of robot A's policy; shown only in that stage.
            self.speed = gui.add_slider(
                "Speed scale", min=bounds.speed_low, max=bounds.speed_high, step=0.05, initial_value=1.0
            )
            self.noise = gui.add_slider(
                "Action noise std", min=0.0, max=bounds.noise_std_max, step=0.005, initial_value=0.0
            )
            self.delay = gui.add_slider(
                "Timing offset (ticks)", min=0, max=bounds.delay_ticks_max, step=1, initial_value=0
            )
            self.seed = gui.add_number("Noise seed", initial_value=0, min=0, step=1)
            self.variation_inputs = (self.speed, self.noise, self.delay, self.seed)
            for handle in self.variation_inputs:
                handle.visible = False
            self.run = gui.add_button("Run policy", color="green")
            self.stop = gui.add_button("Stop policy")
            self.message = gui.add_markdown("")
        self.stages.on_click(lambda event: self._call(self._set_stage, event.client, self.stages.value))
        self.run.on_click(lambda event: self._call(self._deploy, event.client))
        self.stop.on_click(lambda event: self._call(self._stop, event.client))

    def _call(self, action, client: viser.ClientHandle | None, *args: object) -> None:
        try:
            action(browser_client_id(client), *args)
            self.message.content = ""
        except ControlError as refused:
            self.message.content = f"**Refused:** {refused}"
        self.refresh()

    def _set_stage(self, client: str, stage: str) -> None:
        robot = self.stage1_robot.value if STAGES[stage].teleoperable else ""
        self.episodes.set_stage(client, stage, robot)

    def _variation(self) -> m.DeploymentVariation:
        stage = self.console.view().stage
        if stage is None or stage.varied_robot != self.robot.value:
            return m.DeploymentVariation()
        try:
            return m.DeploymentVariation(
                speed=float(self.speed.value),
                noise_std=float(self.noise.value),
                delay_ticks=int(self.delay.value),
                seed=int(self.seed.value),
            )
        except ValueError as error:
            raise ControlError("out_of_bounds", str(error)) from None

    def _deploy(self, client: str) -> None:
        if self.node.value == NO_NODE:
            raise ControlError("unknown_source", "no policy node is on the bus: start one (sai-console policy)")
        token = self.credentials.token(client)
        self.deployer.deploy(client, self.robot.value, self.node.value, token, variation=self._variation())

    def _stop(self, client: str) -> None:
        self.console.act.stop_policy(client, self.robot.value)

    def refresh(self) -> None:
        view = self.console.view()
        stage = view.stage
        offer_nodes(self.node, self.deployer.nodes())
        lines = [f"**{stage.describe()}**" if stage else "No stage chosen: free driving, no episodes."]
        deployments = view.deployments
        for robot in view.robots:
            policy = view.policies.get(robot)
            if policy is None:
                lines.append(f"- Robot {robot}: no policy")
                continue
            described = deployments.get(robot)
            checkpoint = f", `{described.checkpoint}`" if described and described.checkpoint else ""
            varied = ""
            if described is not None and described.variation != m.DeploymentVariation():
                v = described.variation
                varied = f" (speed {v.speed:g}, noise {v.noise_std:g}, offset {v.delay_ticks} ticks)"
            lines.append(f"- Robot {robot}: policy **{policy}**{checkpoint}{varied}")
        missing = view.missing_policies
        if missing:
            lines.append(f"- Needs a policy on {' and '.join(missing)} before an episode")
        text = "\n".join(lines)
        if self.summary.content != text:
            self.summary.content = text
        varied_stage = stage is not None and bool(stage.varied_robot)
        for handle in self.variation_inputs:
            if handle.visible != varied_stage:
                handle.visible = varied_stage
