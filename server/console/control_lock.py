"""The control lock: at most one holder at a time, of one robot; taking it from someone needs
force; once a collection stage is chosen, taking a robot the stage does not teleoperate needs
override and is a safety override (recorded, never a training label)."""

from __future__ import annotations

from dataclasses import dataclass, replace

from server.protocol.refusals import ControlError
from server.protocol.stages import StageRules, stage_rules


@dataclass(frozen=True)
class Holder:
    client: str
    operator: str
    robot: str
    since_s: float
    override: bool = False  # a robot the stage does not teleoperate: its commands are not labels


class ControlLock:
    def __init__(self) -> None:
        self.holder: Holder | None = None
        self.stage: StageRules | None = None  # None: no stage chosen yet, any robot may be teleoperated

    def check_take(self, client: str, robot: str, force: bool, override: bool) -> bool:
        """Raise unless `client` may take `robot` now; whether it would be a safety override."""
        is_override = self.stage is not None and not self.stage.is_label(robot)
        if is_override and not override:
            assert self.stage is not None
            raise ControlError(
                "not_teleoperated",
                f"{self.stage.title} does not teleoperate robot {robot}; take it only as a safety override"
                " (recorded, never a training label)",
            )
        current = self.holder
        if current is not None and current.client != client and not force:
            raise ControlError("held", f"robot {current.robot} is held by {current.operator}; force to take over")
        return is_override

    def require(self, client: str) -> Holder:
        if self.holder is None or self.holder.client != client:
            who = f"held by {self.holder.operator}" if self.holder else "not held"
            raise ControlError("not_holder", f"you do not hold control ({who})")
        return self.holder

    def choose_stage(self, stage: str, robot: str) -> tuple[StageRules, bool]:
        """The stage's rules (server.protocol.stages) and whether they changed. Refused while
        someone holds a robot the stage would not teleoperate (unless as an override); a holder
        whose override the stage teleoperates becomes a labelled holder."""
        try:
            rules = stage_rules(stage, robot)
        except ValueError as error:
            raise ControlError("invalid", str(error)) from None
        holder = self.holder
        if holder is not None and not rules.is_label(holder.robot) and not holder.override:
            raise ControlError(
                "held",
                f"{holder.operator} holds robot {holder.robot}, which {rules.title} does not teleoperate;"
                " release it first",
            )
        if holder is not None and rules.is_label(holder.robot) and holder.override:
            self.holder = replace(holder, override=False)
        changed = self.stage != rules
        self.stage = rules
        return rules, changed
