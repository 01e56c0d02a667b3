"""Evaluation rollouts: phase checkpoints from privileged environment state, and the runner."""
