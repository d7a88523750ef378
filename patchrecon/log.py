"""The package logger and the shared rich console."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.logging import RichHandler

console = Console(stderr=True)
logger = logging.getLogger("patchrecon")


def setup_logging(verbose: bool = False) -> None:
    """Route the package logger to the console; third-party loggers stay quiet unless verbose."""
    level = logging.DEBUG if verbose else logging.INFO
    if not any(isinstance(h, RichHandler) for h in logger.handlers):
        handler = RichHandler(console=console, show_path=False, show_time=False, markup=False)
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
    logging.getLogger().setLevel(logging.DEBUG if verbose else logging.WARNING)


class WarningRecorder(logging.Handler):
    """Keeps the messages of the package logger's warnings (for summary.json and the report).

    Example:
        >>> with recorded_warnings() as got:
        ...     logger.warning("few points")
        >>> got
        ['few points']
    """

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@contextmanager
def recorded_warnings() -> Iterator[list[str]]:
    """Collect the warnings the package logs inside the block into the yielded list."""
    handler = WarningRecorder()
    logger.addHandler(handler)
    try:
        yield handler.messages
    finally:
        logger.removeHandler(handler)
