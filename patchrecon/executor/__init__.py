"""One small seam for per-view work: stages hand a function and its items to an executor.

::

    with open_executor(conf.executor) as ex:
        for out in ex.map(depth_view, todo, shared=job):   # depth_view(job, i) -> result
            if out.lost: ...                               # the worker died: this item only
            else: use(out.item, out.result)

``fn(shared, item)`` must be a module-level function (Ray pickles it by name) and write its outputs
itself, atomically, into the workspace (shared storage on a cluster); what it returns travels back
to the driver. ``shared`` (the network, the scene, the config) is sent once per ``map``: a local
executor passes the object itself, Ray puts it into the object store once and each worker process
deserialises it once. An exception raised by ``fn`` propagates to the stage as it is; a worker
that dies gives an ``Outcome`` with ``lost`` set and the other items go on.

Registry ``EXECUTORS`` (``ExecutorConfig.name``): ``local`` (this process, in order: today's
behaviour, the default) and ``ray`` (``executor/ray_executor.py``, Ray imported only there).
Stages never import Ray.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol

from ..config import ExecutorConfig
from ..errors import PatchreconError


@dataclass
class Outcome:
    """What became of one item: its result, or why it was lost (its worker died)."""

    item: Any
    result: Any = None
    lost: str = ""
    """Empty when the item ran; else the reason (e.g. 'worker died') and ``result`` is None."""


class Executor(Protocol):
    """Runs ``fn(shared, item)`` for every item; yields an Outcome per item."""

    name: str

    def map(self, fn: Callable[[Any, Any], Any], items: Iterable[Any], shared: Any = None,
            ordered: bool = False) -> Iterator[Outcome]:
        """Outcomes in completion order, or in the items' order when ``ordered`` (a bounded window of
        items is in flight either way)."""
        ...

    def workers(self) -> int:
        """How many items run at once."""
        ...

    def close(self) -> None:
        ...


class LocalExecutor:
    """In this process, one item after another, in order (the default)."""

    name = "local"

    def __init__(self, conf: ExecutorConfig | None = None):
        self.conf = conf or ExecutorConfig()

    def map(self, fn: Callable[[Any, Any], Any], items: Iterable[Any], shared: Any = None,
            ordered: bool = False) -> Iterator[Outcome]:
        for item in items:
            yield Outcome(item, fn(shared, item))

    def workers(self) -> int:
        return 1

    def close(self) -> None:
        pass


def _ray(conf: ExecutorConfig) -> Executor:
    from .ray_executor import RayExecutor

    return RayExecutor(conf)


EXECUTORS: dict[str, Callable[[ExecutorConfig], Executor]] = {"local": LocalExecutor, "ray": _ray}


def make_executor(conf: ExecutorConfig | None) -> Executor:
    """The executor ``conf.name`` names (PatchreconError for an unknown name or a missing Ray)."""
    conf = conf or ExecutorConfig()
    if conf.name not in EXECUTORS:
        raise PatchreconError(f"unknown executor '{conf.name}' (choose from {', '.join(EXECUTORS)})")
    return EXECUTORS[conf.name](conf)


@contextmanager
def open_executor(conf: ExecutorConfig | Executor | None) -> Iterator[Executor]:
    """An executor for the block, closed at its end; an executor given (already open) is used as it is
    and left open (``run`` opens one for all its stages)."""
    if conf is not None and not isinstance(conf, ExecutorConfig):
        yield conf
        return
    ex = make_executor(conf)
    try:
        yield ex
    finally:
        ex.close()


__all__ = ["EXECUTORS", "Executor", "LocalExecutor", "Outcome", "make_executor", "open_executor"]
