"""`load_policy`: any manifest (.json) or expert file (.st) as a runnable policy."""

from consensus_cli.policy.composed import load_policy

__all__ = ["load_policy"]
