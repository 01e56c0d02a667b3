"""Per-dimension interventions and partner pauses during policy rollouts: issue 6."""
