"""Eval panel: N rollouts of two deployed policy nodes, with partner pauses at chosen phases,
run by the same EvalRunner as `sai-console eval` (server/eval/background.py); progress and
outcomes as they come."""

from __future__ import annotations

import viser

from server.console.facade import ConsoleFacade
from server.eval.config import EvalConfig
from server.eval.runner import EvalError

from .clients import TabCredentials, browser_client_id
from .stage import NO_NODE, offer_nodes

EVAL_CLIENT = "eval-panel"  # the runner's operator-API client name, the source of its events


class EvalPanel:
    def __init__(
        self,
        server: viser.ViserServer,
        console: ConsoleFacade,
        credentials: TabCredentials,
    ) -> None:
        self.background = console.evaluation
        self.deployer = console.deployer
        self.console, self.backend = console.names
        self.credentials = credentials
        gui = server.gui
        with gui.add_folder("Eval rollouts", order=1.35, expand_by_default=False):
            self.policy_a = gui.add_dropdown("Policy on A", options=[str(NO_NODE)], initial_value=str(NO_NODE))
            self.policy_b = gui.add_dropdown("Policy on B", options=[str(NO_NODE)], initial_value=str(NO_NODE))
            self.rollouts = gui.add_number("Rollouts", initial_value=10, min=1, max=1000, step=1)
            self.first_seed = gui.add_number("First seed", initial_value=0, min=0, step=1)
            self.pauses = gui.add_text("Pauses", initial_value="", hint="CHECKPOINT:ROBOT:SECONDS, comma separated")
            self.timeout_s = gui.add_number("Rollout timeout (s)", initial_value=30.0, min=1.0, step=1.0)
            self.run = gui.add_button("Run eval", color="green")
            self.stop = gui.add_button("Stop eval")
            self.progress = gui.add_markdown("No eval run yet.")
            self.message = gui.add_markdown("")
        self.run.on_click(lambda event: self._start(browser_client_id(event.client)))
        self.stop.on_click(lambda _event: self.background.stop(wait_s=0.0))

    def config(self, client: str) -> EvalConfig:
        """The run the inputs describe; ValueError says what is wrong with them."""
        if NO_NODE in (self.policy_a.value, self.policy_b.value):
            raise ValueError("choose a policy node for each robot (start them with sai-console policy)")
        pauses = [text.strip() for text in self.pauses.value.split(",") if text.strip()]
        return EvalConfig(
            policy_a=self.policy_a.value,
            policy_b=self.policy_b.value,
            rollouts=int(self.rollouts.value),
            first_seed=int(self.first_seed.value),
            pause=pauses,
            timeout_s=float(self.timeout_s.value),
            console=self.console,
            backend=self.backend,
            client=EVAL_CLIENT,
            token=self.credentials.token(client),
        )

    def _start(self, client: str) -> None:
        try:
            self.background.start(self.config(client))
            self.message.content = ""
        except (ValueError, EvalError) as error:
            self.message.content = f"**Refused:** {error}"
        self.refresh()

    def refresh(self) -> None:
        nodes = self.deployer.nodes()
        for dropdown in (self.policy_a, self.policy_b):
            offer_nodes(dropdown, nodes)
        text = self.background.progress().summary()
        if self.progress.content != text:
            self.progress.content = text
