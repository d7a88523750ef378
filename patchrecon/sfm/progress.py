"""Progress display of the SfM steps: one rich line per step, a bar where the step reports counts.

pycolmap's mapper reports each registered image through callbacks; extraction is run in chunks of
photos; steps without a count (matching, triangulation, undistortion) show a spinner and a timer.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.progress import (
    BarColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
)
from rich.text import Text

from ..log import console, logger


class _CountColumn(ProgressColumn):
    """``done/total`` for steps that count, nothing for spinner steps."""

    def render(self, task: Task) -> Text:
        if not task.fields.get("counted"):
            return Text("")
        return Text(f"{int(task.completed)}/{int(task.total or 0)}", style="progress.download")


class StageProgress:
    """A rich Progress shared by the steps of one SfM run (use as a context manager)."""

    def __init__(self, enabled: bool = True) -> None:
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                 _CountColumn(), TimeElapsedColumn(), console=console,
                                 disable=not enabled, transient=False)
        self.timings: dict[str, float] = {}
        """step description → seconds."""

    def __enter__(self) -> StageProgress:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    @contextmanager
    def task(self, description: str, total: int | None = None) -> Iterator[Callable[[int], None]]:
        """Yield ``advance(n)``; the bar is filled (and its time recorded) when the block ends."""
        task_id = self.progress.add_task(description, total=total, counted=total is not None)
        t0 = time.perf_counter()

        def advance(n: int = 1) -> None:
            done = self.progress.tasks[task_id].completed
            limit = total if total is not None else done + n
            self.progress.update(task_id, completed=min(done + n, limit))

        try:
            yield advance
        finally:
            seconds = time.perf_counter() - t0
            self.timings[description] = round(seconds, 2)
            self.progress.update(task_id, total=total or 1, completed=total or 1)
            logger.debug(f"{description}: {seconds:.1f} s")
