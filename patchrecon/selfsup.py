"""`patchrecon selfsupervise WORKSPACE`: adapt the network on the scene's own views (no ground truth).

The stage ``main(conf, ws, overwrite)``, built on the trainer of ``train.py``. Start from
``SelfSupConfig.weights`` ('default' = the shipped checkpoint, 'none', or a path), run at most
``steps`` Adam steps / ``max_minutes`` on random crops of the workspace's views with the same
unsupervised objective as training, and write ``WS/checkpoints/adapted.pt``.

Pseudo-label self-training (``pseudo_rounds`` = R > 0): the steps are split into R rounds; each
round first labels the scene with the network as it is (``pseudo.make_labels``: fusion-confirmed
depths and SfM points → ``WS/pseudo/``), then adapts with the labels' term (``loss.w_pseudo``) added.
Round 1's labels come from the start network (the teacher), round r + 1's from round r's student.

The loss before and after is the mean unsupervised loss (no pseudo-label term) over ``eval_views``
fixed views (evenly spread, centred crops), network in eval mode. An interrupted run continues from
``checkpoints/adapting.pt`` (written every ``checkpoint_every`` steps and at the end of each round)
with the time already spent counted against the budget; a finished labelling pass is reused.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch

from .config import PipelineConfig, dump_yaml
from .data import MVSDataset, read_workspace
from .log import logger
from .runtime import load_weights
from .train import (
    Budget,
    CsvLog,
    StepBatches,
    Trainer,
    format_terms,
    make_trainer,
    restore_state,
    run_steps,
    save_state,
)
from .utils import timed
from .workspace import Workspace

ADAPTED = "adapted.pt"
PARTIAL = "adapting.pt"


def eval_items(n: int, k: int) -> list[int]:
    """``k`` sample indices spread evenly over ``n`` (all when k ≥ n or k ≤ 0).

    Example:
        >>> eval_items(20, 4), eval_items(3, 4)
        ([0, 6, 13, 19], [0, 1, 2])
    """
    if k <= 0 or k >= n:
        return list(range(n))
    return [int(round(x)) for x in np.linspace(0, n - 1, k)]


def round_bounds(steps: int, rounds: int) -> list[tuple[int, int]]:
    """The [start, stop) steps of each round: ``steps`` split evenly (one round when rounds ≤ 0).

    Example:
        >>> round_bounds(10, 0), round_bounds(10, 2), round_bounds(5, 2)
        ([(0, 10)], [(0, 5), (5, 10)], [(0, 2), (2, 5)])
    """
    n = max(1, rounds)
    cuts = [round(steps * k / n) for k in range(n + 1)]
    return list(zip(cuts[:-1], cuts[1:], strict=True))


def _trainer(conf: PipelineConfig, ws: Workspace) -> tuple[Trainer, str]:
    """The starting network (conf.model takes the checkpoint's architecture) in a constant-rate trainer."""
    from .runtime import setup_device

    setup_device(conf.train.device, conf.train.num_threads)
    torch.manual_seed(conf.train.seed)
    w = load_weights(conf.selfsup.weights, conf.model, ws.checkpoints)
    conf.model = w.model_conf
    conf.notes += [w.note] if w.note and w.note not in conf.notes else []
    return make_trainer(conf, w.model, conf.selfsup.lr), w.source


def _partial(path: Path, source: str) -> dict | None:
    """An unfinished adaptation of the same start weights, or None."""
    from .models.registry import read_checkpoint

    if not path.exists():
        return None
    ckpt = read_checkpoint(path)
    if ckpt.get("start_weights") != source:
        logger.info(f"{path} started from other weights: starting over")
        return None
    return ckpt


def main(conf: PipelineConfig, ws: Path, overwrite: bool = False) -> Path:
    """Adapt on the workspace's views; returns ``WS/checkpoints/adapted.pt``."""
    from .pseudo import pseudo_root

    ws = Workspace(ws)
    target, partial = ws.checkpoints / ADAPTED, ws.checkpoints / PARTIAL
    if target.exists() and not overwrite:
        logger.info(f"{target} exists: skipping self-supervision (--overwrite to redo it)")
        return target
    if overwrite:
        partial.unlink(missing_ok=True)
        shutil.rmtree(pseudo_root(ws), ignore_errors=True)
    with timed() as info:
        result = _adapt(conf, ws, target, partial)
    ws.update_summary("selfsupervise", {**info, **result})
    dump_yaml(conf, ws.config_yaml)
    return target


class _Adaptation:
    """The state of one adaptation: trainer, data, budget, log, progress checkpoints."""

    def __init__(self, conf: PipelineConfig, ws: Workspace, partial: Path) -> None:
        sc, tc = conf.selfsup, conf.train
        self.conf, self.ws, self.partial = conf, ws, partial
        self.scene = read_workspace(ws.root)
        self.t, self.source = _trainer(conf, ws)
        self.args = (tc.num_sources, sc.height, sc.width, sc.max_image_size, tc.seed)
        self.evalset = MVSDataset([self.scene], *self.args, random=False)
        self.items = eval_items(len(self.evalset), sc.eval_views)
        ckpt = _partial(partial, self.source)
        self.start, spent = 0, 0.0
        if ckpt is not None:
            restore_state(ckpt, self.t)
            self.start, spent = int(ckpt["step"]), float(ckpt["elapsed_s"])
            logger.info(f"continuing the adaptation at step {self.start} ({spent / 60:.1f} min spent)")
        self.budget = Budget(sc.max_minutes, spent_s=spent)
        resumed = ckpt is not None
        self.before = float(ckpt["loss_before"]) if resumed else self.t.evaluate(self.evalset, self.items)
        ws.logs.mkdir(parents=True, exist_ok=True)
        self.log = CsvLog(ws.logs / "selfsup_log.csv", keep_below=self.start if ckpt is not None else None)
        self.extra = {"start_weights": self.source, "loss_before": self.before}

    def checkpoint(self, step: int) -> None:
        save_state(self.partial, self.t, self.conf, step, self.budget.elapsed(), **self.extra)

    def labels(self, r: int, start: int) -> tuple[dict | None, dict]:
        """Round ``r``'s pseudo-labels as the dataset wants them (None without self-training)."""
        if self.conf.selfsup.pseudo_rounds <= 0:
            return None, {}
        from .pseudo import make_labels

        sc = self.conf.selfsup
        key = {"round": r, "start_weights": self.source, "step": start,
               "settings": [sc.max_image_size, sc.pseudo_min_views, sc.pseudo_max_depth_error, sc.pseudo_sfm,
                            self.conf.depth.num_views]}
        files, summary = make_labels(self.conf, self.ws, self.t.model, self.t.device, key)
        return {(0, i): p for i, p in files.items()}, {"round": r, **summary}

    def run(self) -> tuple[int, dict, list[dict]]:
        """Every round from the resumed step on → (step reached, last terms, label summaries)."""
        sc, step, terms, rounds = self.conf.selfsup, self.start, {}, []
        for r, (a, b) in enumerate(round_bounds(sc.steps, sc.pseudo_rounds), start=1):
            if step >= b:
                continue
            if self.budget.exhausted():
                break
            pseudo, summary = self.labels(r, a)
            rounds += [summary] if summary else []
            dataset = MVSDataset([self.scene], *self.args, pseudo=pseudo)
            label = f"adapt {r}/{sc.pseudo_rounds}" if sc.pseudo_rounds > 0 else "adapt"
            batches = StepBatches(dataset, 1, self.conf.train.seed)
            step, terms = run_steps(self.t, batches, step, b, self.budget, self.log, self.checkpoint, label,
                                    sc.checkpoint_every)
        return step, terms, rounds


def _adapt(conf: PipelineConfig, ws: Workspace, target: Path, partial: Path) -> dict:
    """The adaptation itself (see the module docstring); returns the summary entry."""
    sc = conf.selfsup
    a = _Adaptation(conf, ws, partial)
    logger.info(f"self-supervising on {len(a.evalset)} views from {a.source}: ≤ {sc.steps} steps, "
                f"≤ {sc.max_minutes:g} min, {sc.width}x{sc.height} crops, {sc.pseudo_rounds} pseudo-label "
                f"rounds; loss before {a.before:.4f}")
    step, terms, rounds = a.run()
    after = a.t.evaluate(a.evalset, a.items)
    save_state(target, a.t, conf, step, a.budget.elapsed(), loss_after=after, **a.extra)
    partial.unlink(missing_ok=True)
    logger.info(f"adapted {step} steps ({format_terms(terms)}): loss {a.before:.4f} → {after:.4f} → {target}")
    out = {"steps": step, "loss_before": round(a.before, 5), "loss_after": round(after, 5),
           "weights": a.source, "views": len(a.scene), "checkpoint": str(target)}
    if rounds:
        out["pseudo_rounds"] = rounds
    return out
