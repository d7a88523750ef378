"""The package logger and the shared rich console."""

from __future__ import annotations

import logging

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
