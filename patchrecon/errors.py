"""The one exception type for expected user errors (bad input, missing files, failed SfM)."""


class PatchreconError(Exception):
    """An expected error: the CLI prints its message as one red line and exits non-zero."""
