"""`patchrecon selfsupervise WORKSPACE`: adapt the network on the scene's own views (no ground truth).

Start from ``SelfSupConfig.weights`` ('default' = the shipped checkpoint, 'none', or a path), run at
most ``steps`` Adam steps / ``max_minutes`` on random crops of the workspace's views with the same
unsupervised objective as training, and write ``WS/checkpoints/adapted.pt``. The loss before and after
is the mean total loss over ``eval_views`` fixed views (evenly spread, centred crops), network in
eval mode. An interrupted run continues from ``checkpoints/adapting.pt`` (written every
``checkpoint_every`` steps) with the time already spent counted against the budget.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .config import PipelineConfig, dump_yaml
from .data import MVSDataset, read_workspace
from .log import logger
from .runtime import load_weights, setup_device
from .train import Budget, CsvLog, StepBatches, Trainer, format_terms, restore_state, run_steps, save_state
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


def _trainer(conf: PipelineConfig, ws: Workspace) -> tuple[Trainer, str]:
    """The starting network (conf.model takes the checkpoint's architecture), objective, optimiser."""
    from .losses.total import UnsupervisedLoss

    tc, sc = conf.train, conf.selfsup
    device = setup_device(tc.device, tc.num_threads)
    torch.manual_seed(tc.seed)
    w = load_weights(sc.weights, conf.model, ws.checkpoints)
    conf.model = w.model_conf
    criterion = UnsupervisedLoss(conf.loss, conf.model).to(device)
    conf.notes += [n for n in [w.note, *criterion.notes] if n and n not in conf.notes]
    model = w.model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=sc.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda _: 1.0)  # constant during adaptation
    geometric = conf.loss.w_geometric > 0
    return Trainer(model, criterion, optimizer, scheduler, device, tc.bf16, geometric), w.source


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


def selfsupervise(conf: PipelineConfig, ws: Path, overwrite: bool = False) -> Path:
    """Adapt on the workspace's views; returns ``WS/checkpoints/adapted.pt``."""
    ws = Workspace(ws)
    target, partial = ws.checkpoints / ADAPTED, ws.checkpoints / PARTIAL
    if target.exists() and not overwrite:
        logger.info(f"{target} exists: skipping self-supervision (--overwrite to redo it)")
        return target
    if overwrite:
        partial.unlink(missing_ok=True)
    with timed() as info:
        result = _adapt(conf, ws, target, partial)
    ws.update_summary("selfsupervise", {**info, **result})
    dump_yaml(conf, ws.config_yaml)
    return target


def _adapt(conf: PipelineConfig, ws: Workspace, target: Path, partial: Path) -> dict:
    """The adaptation itself (see the module docstring); returns the summary entry."""
    sc, tc = conf.selfsup, conf.train
    scene = read_workspace(ws.root)
    t, source = _trainer(conf, ws)
    args = (tc.num_sources, sc.height, sc.width, sc.max_image_size, tc.seed)
    dataset, evalset = MVSDataset([scene], *args), MVSDataset([scene], *args, random=False)
    items = eval_items(len(evalset), sc.eval_views)
    ckpt = _partial(partial, source)
    if ckpt is not None:
        restore_state(ckpt, t)
        start, spent, before = int(ckpt["step"]), float(ckpt["elapsed_s"]), float(ckpt["loss_before"])
        logger.info(f"continuing the adaptation at step {start} ({spent / 60:.1f} min spent)")
    else:
        start, spent = 0, 0.0
    budget = Budget(sc.max_minutes, spent_s=spent)
    if ckpt is None:
        before = t.evaluate(evalset, items)
    logger.info(f"self-supervising on {len(dataset)} views from {source}: ≤ {sc.steps} steps, "
                f"≤ {sc.max_minutes:g} min, {sc.width}x{sc.height} crops; loss before {before:.4f}")
    extra = {"start_weights": source, "loss_before": before}

    def checkpoint(step: int) -> None:
        save_state(partial, t, conf, step, budget.elapsed(), **extra)

    ws.logs.mkdir(parents=True, exist_ok=True)
    log = CsvLog(ws.logs / "selfsup_log.csv", keep_below=start if ckpt is not None else None)
    step, terms = run_steps(t, StepBatches(dataset, 1, tc.seed), start, sc.steps, budget, log, checkpoint,
                            "adapt", sc.checkpoint_every)
    after = t.evaluate(evalset, items)
    save_state(target, t, conf, step, budget.elapsed(), loss_after=after, **extra)
    partial.unlink(missing_ok=True)
    logger.info(f"adapted {step} steps ({format_terms(terms)}): loss {before:.4f} → {after:.4f} → {target}")
    return {"steps": step, "loss_before": round(before, 5), "loss_after": round(after, 5),
            "weights": source, "views": len(scene), "checkpoint": str(target)}
