"""Evaluation: rollouts of policies in simulation, their metrics, and `consensus bench` (bench.py)."""
