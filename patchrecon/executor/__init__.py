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

Data-parallel training (``selfsupervise``): ``ex.data_parallel(fn, arg)`` runs ``fn(arg, group)`` in
every process of a group (local: this one alone; Ray: a Ray Train ``TorchTrainer`` of CPU workers
with a gloo process group) and returns rank 0's result; ``Group`` averages gradients and agrees on
when to stop.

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


@dataclass(frozen=True)
class Group:
    """The processes of one data-parallel job (torch.distributed set up when ``size`` > 1)."""

    rank: int = 0
    size: int = 1

    def average_gradients(self, params: Iterable[Any]) -> None:
        """Replace every parameter's gradient by its mean over the group (missing ones count as 0):
        one all-reduce of the flattened gradients."""
        if self.size <= 1:
            return
        import torch
        import torch.distributed as dist

        params = [p for p in params if p.requires_grad]
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.size
        offset = 0
        for p, g in zip(params, grads, strict=True):
            p.grad = flat[offset:offset + g.numel()].view_as(g).clone()
            offset += g.numel()

    def average_buffers(self, module: Any) -> None:
        """Replace the floating-point buffers (batch-norm statistics) by their mean over the group."""
        if self.size <= 1:
            return
        import torch.distributed as dist

        for b in module.buffers():
            if b.is_floating_point():
                dist.all_reduce(b)
                b /= self.size

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is True on some rank (every rank must call it)."""
        if self.size <= 1:
            return flag
        import torch
        import torch.distributed as dist

        t = torch.tensor([1.0 if flag else 0.0])
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)


SOLO = Group()
"""A group of one: this process alone."""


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

    def data_parallel(self, fn: Callable[[Any, Group], Any], arg: Any, workers: int = 0) -> Any:
        """``fn(arg, group)`` in each of ``workers`` processes (0: the executor's count); rank 0's result."""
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

    def data_parallel(self, fn: Callable[[Any, Group], Any], arg: Any, workers: int = 0) -> Any:
        return fn(arg, SOLO)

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


__all__ = ["EXECUTORS", "SOLO", "Executor", "Group", "LocalExecutor", "Outcome", "make_executor",
           "open_executor"]
