"""The SAI curriculum's tables: the models it trains (from which stages, fine-tuned from what), the
policies each collection stage deploys, each stage's seed offset, and which settings of a
finished run redo which steps."""

from __future__ import annotations

# Settings that may change on a finished run, and the steps they set: those steps and every step
# built on them are done again.
RETRAINED = {
    "intervention_weight": ("train pi_A3",),
    "intervention_ticks": ("train pi_A3",),
    "finetune_lr": ("train pi_A3",),
    "lead_in": ("train pi_A3",),
    "stage3_pause_known": ("stage3",),
    "stage3_reaction_s": ("stage3",),
    "stage3_pause_while_moving": ("stage3",),
    "approved_weight": ("train pi_A3",),
}
# The preset's episode counts that may grow on a finished run, and the collection steps they size.
GROWABLE = {"stage1_episodes": ("stage1-A", "stage1-B"), "stage2_episodes": ("stage2",), "stage3_episodes": ("stage3",)}
SEED_OFFSET = {"stage1-A": 0, "stage1-B": 100, "stage2": 200, "stage3": 300}
# checkpoint -> (robot, stages, outcomes, fine-tuned from). Stage-1 demonstrations that failed are
# the demonstrator's own mistakes and are left out of pi_A1 and pi_B1; in Stage 2 and 3 the pair
# may fail through the deployed partner, and what the operator did against it is still the label
# to learn. The reader's outcome filter spans all stages, so pi_A3 would also read a failed
# Stage-1 demonstration (the committed run had none).
MODELS = {
    "pi_A1": ("A", ("stage1",), ("success",), None),
    "pi_B1": ("B", ("stage1",), ("success",), None),
    "pi_B2": ("B", ("stage2",), ("success", "failure"), None),
    "pi_A3": ("A", ("stage1", "stage3"), ("success", "failure"), "pi_A1"),
}
# The policies each later collection stage deploys, per robot.
DEPLOYED = {"stage2": {"A": "pi_A1"}, "stage3": {"A": "pi_A1", "B": "pi_B2"}}


def node_name(model: str) -> str:
    """The bus name of the policy node that serves a model's checkpoint (pi_A1: pi-A1)."""
    return model.replace("_", "-")
