"""`patchrecon train DATA... OUT`: unsupervised training, and the trainer and step loop that the
self-supervision stage (``selfsup.py``, which imports this module, never the reverse) builds on.

Paper recipe: Adam, lr 1e-3 halved every 2 epochs, 4 source views, the PatchMVSNet losses
(``losses.total.UnsupervisedLoss``); no ground-truth depth anywhere. One step = one batch of samples
(``data.MVSDataset``): the reference group and the best-source group go through the network in one
forward pass (batch 2B), then the loss compares them.

Determinism and resume: the samples of step s depend only on (seed, s) (epoch order and crops are
drawn from generators seeded by them), and a checkpoint holds the model, optimiser, scheduler, step
and RNG states, so ``--resume`` continues exactly as an uninterrupted run would (bit-identical on
the CPU with the same thread count).

Outputs: ``OUT/checkpoints/last.pt`` (+ ``step_<n>.pt`` every ``checkpoint_every`` steps),
``OUT/train_log.csv`` (every loss term of every step), ``OUT/config.yaml``.
"""

from __future__ import annotations

import csv
import math
import random
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .config import PipelineConfig, dump_yaml, from_dict
from .data import MVSDataset, build_dataset
from .errors import PatchreconError
from .log import console, logger
from .runtime import DEFAULT_WEIGHTS, Weights, autocast, bf16_supported, load_weights, setup_device

__all__ = ["train", "Trainer", "make_trainer", "build_trainer", "run_steps", "load_weights", "Weights",
           "DEFAULT_WEIGHTS", "autocast", "bf16_supported", "setup_device"]

TERMS_SHOWN = ("total", "photo", "ssim", "geometric", "smooth", "feature", "pseudo")
"""Loss terms shown in the progress bar (the CSV gets every term, per stage too)."""


# ---------------------------------------------------------------------------------------------
# Batches per step (stateless: step → batch)


class StepBatches(torch.utils.data.Dataset):
    """Item s = the collated batch of step s: epoch s // steps_per_epoch, samples from that epoch's
    permutation (seeded by (seed, epoch)). Lets a DataLoader with workers stay deterministic."""

    def __init__(self, dataset: MVSDataset, batch_size: int, seed: int) -> None:
        self.dataset, self.batch_size, self.seed = dataset, max(1, batch_size), seed
        self.steps_per_epoch = math.ceil(len(dataset) / self.batch_size)

    def __len__(self) -> int:
        return 1 << 62

    def indices(self, step: int) -> tuple[int, list[int]]:
        epoch, pos = divmod(step, self.steps_per_epoch)
        order = np.random.default_rng([self.seed, epoch, 0x5EED]).permutation(len(self.dataset))
        return epoch, [int(i) for i in order[pos * self.batch_size:(pos + 1) * self.batch_size]]

    def __getitem__(self, step: int) -> dict:
        epoch, idx = self.indices(step)
        self.dataset.set_epoch(epoch)
        batch = torch.utils.data.default_collate([self.dataset[i] for i in idx])
        batch["step"], batch["epoch"] = step, epoch
        return batch


def batches(steps: StepBatches, start: int, stop: int, num_workers: int, pin: bool) -> Iterator[dict]:
    """Batches of steps start … stop−1 in order."""
    loader = torch.utils.data.DataLoader(steps, batch_size=None, sampler=range(start, stop),
                                         num_workers=num_workers, pin_memory=pin)
    yield from loader


# ---------------------------------------------------------------------------------------------
# One step


@dataclass
class Trainer:
    """What a step needs: network, objective, optimiser, schedule, device, precision."""

    model: nn.Module
    criterion: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    device: torch.device
    bf16: bool = False
    geometric: bool = True
    """Run the best-source group too (needed by the geometric term)."""
    skipped: int = 0
    """Steps whose loss was not finite (no update made)."""
    frozen: tuple[str, ...] = ()
    """Name prefixes of the modules kept fixed (``train.freeze``): no gradients, batch norms in eval
    mode (their running statistics stay)."""

    def train_mode(self) -> None:
        """The network in training mode, its frozen modules in eval mode."""
        self.model.train()
        for name, module in self.model.named_modules():
            if name and any(name.startswith(f) for f in self.frozen):
                module.eval()

    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """(scalar loss, terms) of a batch (B samples; the network sees 2B with the best sources)."""
        b = {k: v.to(self.device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
        keys = ("images", "K", "cam_from_world", "depth_min", "depth_max")
        n = b["images"].shape[0]
        with autocast(self.device, self.bf16):
            if self.geometric:
                out = self.model(*(torch.cat([b[k], b[f"best_{k}"]]) for k in keys))
                out_ref, out_best = split_outputs(out, n)
            else:
                out_ref, out_best = self.model(*(b[k] for k in keys)), None
        return self.criterion(b, to_float(out_ref), to_float(out_best))

    def step(self, batch: dict) -> dict[str, float]:
        """One optimisation step; returns the loss terms as floats."""
        self.train_mode()
        loss, terms = self.loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
            self.optimizer.step()
        else:
            self.skipped += 1
            logger.warning(f"step {batch.get('step')}: loss is not finite, no update")
        self.scheduler.step()
        return {k: float(v) for k, v in terms.items()}

    @torch.no_grad()
    def evaluate(self, dataset: MVSDataset, items: list[int]) -> float:
        """Mean total loss over fixed samples, network in eval mode."""
        self.model.eval()
        losses = []
        for i in items:
            batch = torch.utils.data.default_collate([dataset[i]])
            losses.append(float(self.loss(batch)[0]))
        return float(np.mean(losses))


def split_outputs(out, n: int):
    """Split every tensor of a network output (nested dicts / lists) along batch: [:n], [n:]."""
    if torch.is_tensor(out):
        return out[:n], out[n:]
    if isinstance(out, dict):
        pairs = {k: split_outputs(v, n) for k, v in out.items()}
        return {k: p[0] for k, p in pairs.items()}, {k: p[1] for k, p in pairs.items()}
    if isinstance(out, (list, tuple)):
        pairs = [split_outputs(v, n) for v in out]
        return [p[0] for p in pairs], [p[1] for p in pairs]
    return out, out


def to_float(out):
    """Floating tensors of a network output as float32 (the losses run in float32)."""
    if out is None:
        return None
    if torch.is_tensor(out):
        return out.float() if out.is_floating_point() else out
    if isinstance(out, dict):
        return {k: to_float(v) for k, v in out.items()}
    if isinstance(out, (list, tuple)):
        return [to_float(v) for v in out]
    return out


# ---------------------------------------------------------------------------------------------
# Logging, budgets, state


class CsvLog:
    """``train_log.csv``: one row per step (step, epoch, lr, seconds, then every loss term)."""

    def __init__(self, path: Path, keep_below: int | None = None) -> None:
        self.path, self.columns = Path(path), None
        if self.path.exists() and keep_below is not None:
            with open(self.path, newline="") as f:
                rows = list(csv.DictReader(f))
            self.columns = list(rows[0].keys()) if rows else None
            rows = [r for r in rows if int(r["step"]) < keep_below]  # a crash may have logged past it
            self._rewrite(rows)
        else:  # a fresh run: the log exists from the start, empty until the first step
            self._rewrite([])

    def _rewrite(self, rows: list[dict]) -> None:
        with open(self.path, "w", newline="") as f:
            if self.columns:
                w = csv.DictWriter(f, self.columns)
                w.writeheader()
                w.writerows(rows)

    def write(self, row: dict) -> None:
        """Append ``row``; a term the log has no column for yet (a pseudo-label round after a
        photometric one) widens it, the earlier rows left empty there."""
        if self.columns is None:
            head = ["step", "epoch", "lr", "seconds"]
            self.columns = head + sorted(k for k in row if k not in head)
            self._rewrite([])
        elif new := sorted(k for k in row if k not in self.columns):
            with open(self.path, newline="") as f:
                rows = list(csv.DictReader(f))
            self.columns += new
            self._rewrite(rows)
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.columns, extrasaction="ignore").writerow(row)


@dataclass
class Budget:
    """Stop rule: a step count and/or a wall-time budget (minutes; 0 = none)."""

    max_minutes: float = 0.0
    spent_s: float = 0.0
    """Seconds already used by earlier runs (resume)."""
    t0: float = field(default_factory=time.perf_counter)

    def elapsed(self) -> float:
        return self.spent_s + time.perf_counter() - self.t0

    def exhausted(self) -> bool:
        return self.max_minutes > 0 and self.elapsed() >= 60 * self.max_minutes


def rng_state() -> dict:
    """Python, NumPy and torch RNG states as tensors / lists (loadable with weights_only)."""
    np_state = np.random.get_state()
    state = {"python": list(random.getstate()[1]), "python_pos": random.getstate()[2],
             "numpy": torch.from_numpy(np_state[1].astype(np.int64)), "numpy_pos": int(np_state[2]),
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate((3, tuple(state["python"]), state["python_pos"]))
    np.random.set_state(("MT19937", state["numpy"].numpy().astype(np.uint32), state["numpy_pos"], 0, 0.0))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_state(path: Path, t: Trainer, conf: PipelineConfig, step: int, elapsed: float, **extra) -> Path:
    """Checkpoint (INTERFACES.md format) + optimiser, scheduler, RNG states and the time spent."""
    from .models.registry import save_checkpoint

    return save_checkpoint(path, t.model, conf.model, step, conf, optimizer=t.optimizer.state_dict(),
                           scheduler=t.scheduler.state_dict(), rng=rng_state(), elapsed_s=elapsed, **extra)


def restore_state(ckpt: dict, t: Trainer) -> None:
    t.model.load_state_dict(ckpt["model"])
    t.optimizer.load_state_dict(ckpt["optimizer"])
    t.scheduler.load_state_dict(ckpt["scheduler"])
    set_rng_state(ckpt["rng"])


def progress():
    """A rich progress bar with a column of loss terms."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TextColumn("{task.fields[terms]}"), console=console)


def format_terms(terms: dict[str, float]) -> str:
    return " ".join(f"{k} {terms[k]:.4f}" for k in TERMS_SHOWN if k in terms)


def run_steps(t: Trainer, steps: StepBatches, start: int, stop: int, budget: Budget, log: CsvLog,
              checkpoint, label: str, every: int, num_workers: int = 0) -> tuple[int, dict]:
    """Steps start … stop−1 (or until the budget runs out) with a progress bar and the CSV log.

    ``checkpoint(step)`` is called every ``every`` steps and at the end. Returns (step reached, last
    terms)."""
    step, terms = start, {}
    with progress() as bar:
        task = bar.add_task(label, total=stop, completed=start, terms="")
        for batch in batches(steps, start, stop, num_workers, t.device.type == "cuda"):
            if budget.exhausted():
                logger.info(f"{label}: time budget reached after step {step}")
                break
            t0 = time.perf_counter()
            lr = t.optimizer.param_groups[0]["lr"]
            terms = t.step(batch)
            step = batch["step"] + 1
            log.write({"step": batch["step"], "epoch": batch["epoch"], "lr": lr,
                       "seconds": round(time.perf_counter() - t0, 3), **terms})
            bar.update(task, completed=step, terms=format_terms(terms))
            if every > 0 and step % every == 0 and step < stop:
                checkpoint(step)
    checkpoint(step)
    return step, terms


# ---------------------------------------------------------------------------------------------
# train


RESUME_KEEPS_NEW = ("epochs", "max_steps", "max_minutes", "checkpoint_every", "device", "num_workers",
                    "num_threads", "bf16")
"""TrainConfig fields a resumed run takes from the new command line; the rest comes from the checkpoint."""


def make_trainer(conf: PipelineConfig, model: nn.Module, lr: float, halve_every_steps: int = 0) -> Trainer:
    """``model`` on ``conf.train.device`` with the objective of ``conf.loss``, Adam at ``lr`` and a
    step-wise schedule (halved every ``halve_every_steps``; 0: constant)."""
    from .losses.total import UnsupervisedLoss

    tc = conf.train
    device = setup_device(tc.device, tc.num_threads)
    model = model.to(device)
    criterion = UnsupervisedLoss(conf.loss, conf.model).to(device)
    conf.notes += [n for n in criterion.notes if n not in conf.notes]
    optimizer = torch.optim.Adam(trainable(model, tc.freeze), lr=lr)
    if halve_every_steps > 0:
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=halve_every_steps, gamma=0.5)
    else:
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda _: 1.0)
    return Trainer(model, criterion, optimizer, scheduler, device, tc.bf16, conf.loss.w_geometric > 0,
                   frozen=tuple(tc.freeze))


def trainable(model: nn.Module, freeze: tuple[str, ...]) -> list[nn.Parameter]:
    """The parameters the optimiser updates: all but those named with a ``freeze`` prefix (which stop
    taking gradients)."""
    out = []
    for name, p in model.named_parameters():
        if any(name.startswith(f) for f in freeze):
            p.requires_grad_(False)
        else:
            out.append(p)
    if not out:
        raise PatchreconError(f"train.freeze {list(freeze)} leaves no parameter to train")
    return out


def build_trainer(conf: PipelineConfig, steps_per_epoch: int, lr: float, halve_every_steps: int) -> Trainer:
    """Model (random init or ``conf.train.init_weights``), objective, Adam and the step-wise schedule."""
    from .models.registry import build_model

    setup_device(conf.train.device, conf.train.num_threads)
    torch.manual_seed(conf.train.seed)
    if conf.train.init_weights:
        w = load_weights(conf.train.init_weights, conf.model)
        model, conf.model = w.model, w.model_conf
        conf.notes += [w.note] if w.note else []
    else:
        model = build_model(conf.model)
    return make_trainer(conf, model, lr, max(1, halve_every_steps))


def _resumed_config(conf: PipelineConfig, ckpt: dict) -> PipelineConfig:
    """The checkpoint's config with the budget fields of ``conf.train`` (see RESUME_KEEPS_NEW)."""
    old = from_dict(PipelineConfig, ckpt["config"])
    for name in RESUME_KEEPS_NEW:
        setattr(old.train, name, getattr(conf.train, name))
    return old


def train(conf: PipelineConfig, data: list[Path], out: Path, resume: bool = False) -> Path:
    """Train on every scene under ``data``; returns ``OUT/checkpoints/last.pt``."""
    from .models.registry import read_checkpoint

    out = Path(out)
    last = out / "checkpoints" / "last.pt"
    ckpt = None
    if last.exists() and not resume:
        raise PatchreconError(f"{out} already holds a training run: pass --resume to continue it, "
                              "or choose another output folder")
    if resume and last.exists():
        ckpt = read_checkpoint(last)
        conf = _resumed_config(conf, ckpt)
    elif resume:
        logger.info(f"nothing to resume in {out}: starting a new run")
    tc = conf.train
    dataset = build_dataset(data, tc.num_sources, tc.height, tc.width, tc.max_image_size, tc.seed,
                            cam_format=tc.cam_format, pseudo_labels=tc.pseudo_labels)
    steps = StepBatches(dataset, tc.batch_size, tc.seed)
    total = tc.epochs * steps.steps_per_epoch
    total = min(total, tc.max_steps) if tc.max_steps > 0 else total
    t = build_trainer(conf, steps.steps_per_epoch, tc.lr, tc.lr_halve_every * steps.steps_per_epoch)
    start, spent = 0, 0.0
    if ckpt is not None:
        restore_state(ckpt, t)
        start, spent = int(ckpt["step"]), float(ckpt.get("elapsed_s", 0.0))
        logger.info(f"resuming {last} at step {start}")
    out.mkdir(parents=True, exist_ok=True)
    dump_yaml(conf, out / "config.yaml")
    budget = Budget(tc.max_minutes, spent_s=spent)
    if start >= total:
        logger.info(f"{out}: already at step {start} of {total}")
        return last
    log = CsvLog(out / "train_log.csv", keep_below=start if ckpt is not None else None)
    meta = {"data": [str(p) for p in data], "steps_per_epoch": steps.steps_per_epoch}

    def checkpoint(step: int) -> None:
        save_state(last, t, conf, step, budget.elapsed(), **meta)
        if tc.checkpoint_every > 0 and step % tc.checkpoint_every == 0:
            save_state(out / "checkpoints" / f"step_{step:06d}.pt", t, conf, step, budget.elapsed(), **meta)

    logger.info(f"training {conf.model.backbone}: {len(dataset)} samples, {steps.steps_per_epoch} steps "
                f"per epoch, steps {start}→{total}, {tc.width}x{tc.height}, {tc.num_sources} sources, "
                f"device {t.device}, bf16 {'on' if tc.bf16 and bf16_supported(t.device) else 'off'}")
    step, terms = run_steps(t, steps, start, total, budget, log, checkpoint, "train", tc.checkpoint_every,
                            tc.num_workers)
    logger.info(f"step {step}: {format_terms(terms)} → {last}")
    return last

