"""The SAI collection stages, written down once: who is teleoperated, who runs a policy.

- stage1: an operator teleoperates robot A (or B, chosen with the stage: the unilateral
  demonstrations of B that Independent Imitation trains pi_B(1) from); its partner is a
  compliant human or passive one (in the simulator: the compliant partner standing in for the
  other robot, or a policy node).
- stage2: robot A runs its frozen policy (with bounded deployment variation) and the operator
  teleoperates robot B against it.
- stage3: both robots run policies; the operator intervenes on robot A, on the dims chosen.
- eval: both robots run policies; nobody teleoperates (pauses test yielding).

A person may always take a robot the stage does not teleoperate, as a safety override: it is
allowed, recorded, and flagged so that the training reader never uses it as a label.
"""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class StageRules:
    name: str
    title: str
    teleoperated: str  # the robot whose operator commands are this stage's training labels; "" for none
    policy_robots: tuple[str, ...]  # robots that must run a deployed policy while an episode records
    varied_robot: str  # the robot whose deployment variation the stage exposes; "" for none
    teleoperable: tuple[str, ...] = ()  # robots that may be chosen as the teleoperated one instead
    interventions: bool = False  # its labels are a person's corrections of a policy rollout (weighted in training)

    def is_label(self, robot: str) -> bool:
        return robot == self.teleoperated

    def describe(self) -> str:
        who = f"robot {self.teleoperated} is teleoperated" if self.teleoperated else "nobody is teleoperated"
        runs = f"policies run on {' and '.join(self.policy_robots)}" if self.policy_robots else "no policy needed"
        return f"{self.title}: {who}; {runs}"


STAGES: dict[str, StageRules] = {
    rules.name: rules
    for rules in (
        StageRules("stage1", "Stage 1 (bootstrap A)", "A", (), "", teleoperable=("A", "B")),
        StageRules("stage2", "Stage 2 (teleoperate B against A's policy)", "B", ("A",), "A"),
        StageRules("stage3", "Stage 3 (intervene on A)", "A", ("A", "B"), "", interventions=True),
        StageRules("eval", "Evaluation (both policies)", "", ("A", "B"), ""),
    )
}


def stage_rules(name: str, robot: str = "") -> StageRules:
    """The stage's rules; `robot` picks its teleoperated robot where the stage allows a choice
    (stage1: A or B), "" keeps the default."""
    try:
        rules = STAGES[name]
    except KeyError:
        raise ValueError(f"unknown stage {name!r}; stages: {', '.join(STAGES)}") from None
    if not robot or robot == rules.teleoperated:
        return rules
    if robot not in rules.teleoperable:
        raise ValueError(f"{rules.title} teleoperates robot {rules.teleoperated or 'none'}; it cannot be {robot}")
    return replace(
        rules, teleoperated=robot, title=rules.title.replace(f"bootstrap {rules.teleoperated}", f"bootstrap {robot}")
    )


def labels_are_interventions(stage: str) -> bool:
    """Whether an episode of `stage` labels a person's corrections of a policy rollout (stage 3)."""
    rules = STAGES.get(stage)
    return rules is not None and rules.interventions
