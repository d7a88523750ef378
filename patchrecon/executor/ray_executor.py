"""The Ray executor: every item is one Ray task (one CPU), ``shared`` is in the object store once.

Which cluster (``ExecutorConfig.address``): HOST:PORT or 'auto' joins a running one (`ray start
--head` on the head node, `ray start --address HEAD:6379` on the others); empty takes
``RAY_ADDRESS``, else starts a private instance on this machine (``num_workers`` CPUs, a small
object store, no dashboard, its session folder under /tmp) that stops with the executor. The
cluster is reached on the first ``map``, so a resumed run with nothing left to do starts nothing.

Workers import ``patchrecon`` (installed on every node) and read and write the workspace by its
path: on a real cluster it is shared storage mounted at the same path everywhere. A task whose
worker dies (killed, out of memory, node lost) is resubmitted ``max_retries`` times, then its item
comes back ``lost``; the other items go on.

``data_parallel``: a Ray Train ``TorchTrainer`` (v2 API) of ``num_workers`` CPU workers, gloo
process group; every worker runs ``fn(arg, Group(rank, size))``, rank 0's result comes back (as
JSON). The run's Ray Train folder is a temporary one, removed afterwards (the stage writes its own
checkpoints into the workspace).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from ..config import ExecutorConfig
from ..errors import PatchreconError
from ..log import logger
from . import Group, Outcome

INSTALL = "pip install 'patchrecon[distributed]'"

_SHARED: dict[str, Any] = {}
"""In a worker process: the deserialised ``shared`` object of the latest map, by object id."""


def _import_ray():
    try:
        import ray
    except ImportError as e:
        raise PatchreconError(f"--executor ray needs Ray, which is not installed: {INSTALL}") from e
    return ray


def _run(fn: Callable[[Any, Any], Any], box: list, item: Any) -> Any:
    """Worker side: ``fn(shared, item)``; ``box`` holds the ObjectRef of ``shared`` (in a list, so
    Ray passes the reference instead of fetching it for every task)."""
    import ray

    key = box[0].hex()
    if key not in _SHARED:
        _SHARED.clear()
        _SHARED[key] = ray.get(box[0])
    return fn(_SHARED[key], item)


def _train_loop(config: dict) -> None:
    """Ray Train worker: ``fn(arg, group)``; rank 0 reports its result as a checkpoint (result.json),
    the others report nothing (every rank must report)."""
    import ray.train

    ctx = ray.train.get_context()
    group = Group(ctx.get_world_rank(), ctx.get_world_size())
    result = config["fn"](config["arg"], group)
    if group.rank != 0:
        ray.train.report({})
        return
    with tempfile.TemporaryDirectory() as d:
        Path(d, "result.json").write_text(json.dumps(result, default=str))
        ray.train.report({}, checkpoint=ray.train.Checkpoint.from_directory(d))


class RayExecutor:
    """Items as Ray tasks on a cluster (see the module docstring)."""

    name = "ray"

    def __init__(self, conf: ExecutorConfig):
        self.conf = conf
        self.ray = _import_ray()
        self._owned = False
        self._temp: str | None = None
        self._task = None

    # -- the cluster ---------------------------------------------------------------------------
    def _connect(self) -> None:
        ray = self.ray
        if self._task is not None:
            return
        if not ray.is_initialized():
            address = self.conf.address or os.environ.get("RAY_ADDRESS", "")
            self._join(address) if address else self._start_private()
        self._task = ray.remote(_run).options(num_cpus=1, max_retries=self.conf.max_retries)

    def _join(self, address: str) -> None:
        try:
            self.ray.init(address=address, logging_level=logging.WARNING)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise PatchreconError(f"cannot join the Ray cluster at '{address}': {e}") from e
        self._owned = True  # our connection (the cluster itself stays up)
        logger.info(f"joined the Ray cluster at {address}: {self.workers()} CPUs")

    def _start_private(self) -> None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        cpus = self.conf.num_workers or os.cpu_count() or 1
        if self.conf.temp_dir:
            temp = self.conf.temp_dir
        else:
            temp = self._temp = tempfile.mkdtemp(prefix="patchrecon-ray-", dir="/tmp")  # short: sockets
        self.ray.init(address="local", num_cpus=cpus, object_store_memory=self.conf.object_store_mb << 20,
                      include_dashboard=False, _temp_dir=temp, logging_level=logging.WARNING)
        self._owned = True
        logger.info(f"started a private Ray instance: {cpus} workers, session folder {temp}")

    def workers(self) -> int:
        self._connect()
        if self.conf.num_workers > 0:
            return self.conf.num_workers
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def data_parallel(self, fn: Callable[[Any, Group], Any], arg: Any, workers: int = 0) -> Any:
        """``fn(arg, group)`` on a TorchTrainer of ``workers`` (0: ``workers()``) CPU workers."""
        self._connect()
        from ray.train import RunConfig, ScalingConfig
        from ray.train.torch import TorchConfig, TorchTrainer

        n = workers or self.workers()
        storage = tempfile.mkdtemp(prefix="patchrecon-train-")
        trainer = TorchTrainer(
            _train_loop, train_loop_config={"fn": fn, "arg": arg}, torch_config=TorchConfig(backend="gloo"),
            scaling_config=ScalingConfig(num_workers=n, use_gpu=False, resources_per_worker={"CPU": 1}),
            run_config=RunConfig(storage_path=storage, name="patchrecon"))
        logger.info(f"data-parallel training on Ray Train: {n} workers (gloo)")
        try:
            try:
                result = trainer.fit()
            except Exception as e:  # noqa: BLE001 - Ray Train wraps the workers' errors
                raise PatchreconError(f"Ray Train failed: {_first_line(e)}") from e
            if getattr(result, "error", None) is not None:
                raise PatchreconError(f"Ray Train failed: {_first_line(result.error)}")
            with result.checkpoint.as_directory() as d:
                return json.loads(Path(d, "result.json").read_text())
        finally:
            shutil.rmtree(storage, ignore_errors=True)

    def close(self) -> None:
        if self._owned and self.ray.is_initialized():
            self.ray.shutdown()
        self._owned, self._task = False, None
        if self._temp:
            shutil.rmtree(self._temp, ignore_errors=True)
            self._temp = None

    # -- work ----------------------------------------------------------------------------------
    def map(self, fn: Callable[[Any, Any], Any], items: Iterable[Any], shared: Any = None,
            ordered: bool = False) -> Iterator[Outcome]:
        """Up to twice the workers' count of tasks in flight; results fetched as they finish."""
        self._connect()
        items, window = list(items), 2 * self.workers()
        box = [self.ray.put(shared)]
        pending: dict[Any, int] = {}
        done: dict[int, Outcome] = {}
        submitted = emitted = 0
        try:
            while emitted < len(items):
                while submitted < len(items) and len(pending) + len(done) < window:
                    pending[self._task.remote(fn, box, items[submitted])] = submitted
                    submitted += 1
                ready, _ = self.ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    k = pending.pop(ref)
                    done[k] = self._outcome(ref, items[k])
                for out in self._release(done, emitted, ordered):
                    emitted += 1
                    yield out
        finally:
            for ref in pending:
                self.ray.cancel(ref, force=True)

    @staticmethod
    def _release(done: dict[int, Outcome], emitted: int, ordered: bool) -> list[Outcome]:
        """The outcomes that may be yielded now (removed from ``done``)."""
        if not ordered:
            out = list(done.values())
            done.clear()
            return out
        out = []
        while emitted + len(out) in done:
            out.append(done.pop(emitted + len(out)))
        return out

    def _outcome(self, ref: Any, item: Any) -> Outcome:
        exc = self.ray.exceptions
        try:
            return Outcome(item, self.ray.get(ref))
        except exc.RayTaskError as e:  # fn raised: the stage sees its error
            cause = getattr(e, "cause", None)
            raise (cause if isinstance(cause, PatchreconError) else e) from None
        except exc.RayError as e:  # the worker (or its node) died
            reason = str(e).strip().splitlines()[0] if str(e).strip() else ""
            return Outcome(item, lost=f"{type(e).__name__}: {reason}"[:200])


def _first_line(e: BaseException) -> str:
    cause = e
    while cause.__cause__ is not None:
        cause = cause.__cause__
    text = str(cause).strip()
    return f"{type(cause).__name__}: {text.splitlines()[0] if text else ''}"[:300]
