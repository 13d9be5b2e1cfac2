"""The one error type a user can cause. The CLI prints its message on one line and exits non-zero."""


class ConsensusError(Exception):
    """A problem with the user's input (file, option, data) and what to do about it."""
