"""Interventions on policy rollouts: which dims a person corrects (correction.py), takeover and
hand-back with the blended command (takeover.py), and partner pauses, timed (pauses.py)."""
