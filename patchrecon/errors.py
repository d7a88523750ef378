"""The one exception type for expected user errors (bad input, missing files, failed SfM)."""


class PatchreconError(Exception):
    """An expected error: the CLI prints its message as one red line and exits non-zero."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C inside a stage of `run`; ``where`` says where it stopped (stage, view or step).

    ``Interrupted.last`` keeps the latest place: typer turns a KeyboardInterrupt into exit code 130
    and drops the exception before the CLI's ``main()`` could read it.
    """

    last = ""

    def __init__(self, where: str) -> None:
        super().__init__(where)
        self.where = where
        Interrupted.last = where
