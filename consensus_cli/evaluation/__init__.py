"""Evaluation: rollouts of policies in simulation and their metrics."""
