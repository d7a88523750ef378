"""`patchrecon selfsupervise WORKSPACE`: adapt the network on the scene's own views (no ground truth).

The stage ``main(conf, ws, overwrite)``, built on the trainer of ``train.py``. Start from
``SelfSupConfig.weights`` ('default' = the shipped checkpoint, 'none', or a path), run at most
``steps`` Adam steps / ``max_minutes`` on random crops of the workspace's views with the unsupervised
objective of training, and write ``WS/checkpoints/adapted.pt``. Which objective: with
``objective='checkpoint'`` (the default) the one the start checkpoint was trained with (its recorded
``loss`` section; ``loss`` fields set away from their defaults are kept), so adaptation goes on
minimising what the network learnt to minimise (``checkpoint_objective``).

Pseudo-label self-training (``pseudo_rounds`` = R > 0): the steps are split into R rounds; each
round first labels the scene with the network as it is (``pseudo.make_labels``: fusion-confirmed
depths and SfM points → ``WS/pseudo/``), then adapts with the labels' term (``loss.w_pseudo``) added.
Round 1's labels come from the start network (the teacher), round r + 1's from round r's student;
with ``pseudo_teacher='adapted'`` a photometric round comes first (the steps are split over
1 + R rounds), so the first labels come from the photometrically adapted network.

The loss before and after is the mean unsupervised loss (no pseudo-label term) over ``eval_views``
fixed views (evenly spread, centred crops), network in eval mode. An interrupted run continues from
``checkpoints/adapting.pt`` (written every ``checkpoint_every`` steps and at the end of each round)
with the time already spent counted against the budget; a finished labelling pass is reused.

Data-parallel (``executor`` other than local, e.g. ``--executor ray``: Ray Train, gloo, CPU
workers): every worker runs the same adaptation from the same weights on its own sample order
(seed + rank), the gradients are averaged over the workers before each Adam step (the effective
batch is the workers' count), so the weights stay identical everywhere; rank 0 writes the
checkpoints and ``logs/selfsup_log.csv``, rank r > 0 ``logs/selfsup_log.rank<r>.csv``. The stop on
time is agreed by all ranks. Pseudo-label rounds and the validation run only locally (a data-parallel
adaptation goes without them, saying so).

Validation (``validate``, on by default, local runs; `run` sizes it with ``auto_size``, see
``selfsup_sizing``): every ``val_every`` steps of a round (by default once, after its last step), the share of
a view's pixels that fusion's consistency test confirms after the depth stage's planes pass and
refinement (``selfsup_validation``); the adaptation stops after ``val_patience`` checks without gain
and keeps the best weights. When no check beats the start weights (or the first check does not),
``adapted.pt`` holds the start weights, with ``discarded`` saying why (also in summary.json): depth
then uses the start weights. A plan with ``skip`` (too little budget) writes the start weights
without adapting.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict, dataclass, replace
from functools import partial as bind
from pathlib import Path

import numpy as np
import torch

from .config import ExecutorConfig, LossConfig, ModelConfig, PipelineConfig, dump_yaml, from_dict, to_dict
from .data import MVSDataset, read_workspace
from .errors import PatchreconError
from .executor import SOLO, Executor, Group, open_executor
from .log import logger
from .runtime import Weights, load_weights
from .selfsup_sizing import Plan, adaptation_rounds, check_every
from .selfsup_sizing import apply as apply_plan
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
BEST = "adapting_best.pt"


def eval_items(n: int, k: int) -> list[int]:
    """``k`` sample indices spread evenly over ``n`` (all when k ≥ n or k ≤ 0).

    Example:
        >>> eval_items(20, 4), eval_items(3, 4)
        ([0, 6, 13, 19], [0, 1, 2])
    """
    if k <= 0 or k >= n:
        return list(range(n))
    return [int(round(x)) for x in np.linspace(0, n - 1, k)]


def _trainer(conf: PipelineConfig, ws: Workspace) -> tuple[Trainer, Weights]:
    """The starting network (conf.model takes the checkpoint's architecture) in a constant-rate trainer."""
    from .runtime import setup_device

    setup_device(conf.train.device, conf.train.num_threads)
    torch.manual_seed(conf.train.seed)
    w = load_weights(conf.selfsup.weights, conf.model, ws.checkpoints)
    conf.model = w.model_conf
    conf.notes += [w.note] if w.note and w.note not in conf.notes else []
    if conf.selfsup.objective == "checkpoint":
        conf.loss = checkpoint_objective(conf.loss, w.source)
    elif conf.selfsup.objective != "config":
        raise PatchreconError("selfsup.objective must be 'checkpoint' or 'config', "
                              f"got '{conf.selfsup.objective}'")
    return make_trainer(conf, w.model, conf.selfsup.lr), w


def checkpoint_objective(loss: LossConfig, source: str) -> LossConfig:
    """``loss`` with every field still at its default replaced by the start checkpoint's training value
    (its recorded ``config.loss``); ``loss`` as it is for a random start or a checkpoint without one."""
    from .models.registry import read_checkpoint

    path = Path(source)
    if not path.is_file():
        return loss
    recorded = (read_checkpoint(path).get("config") or {}).get("loss")
    if not isinstance(recorded, dict):
        return loss
    default, mine = to_dict(LossConfig()), to_dict(loss)
    merged = {k: recorded[k] if k in recorded and v == default[k] else v for k, v in mine.items()}
    changed = {k: merged[k] for k in mine if merged[k] != mine[k]}
    if changed:
        logger.info(f"adapting with the objective {path.name} was trained with: "
                    + ", ".join(f"loss.{k}={v}" for k, v in changed.items()))
    return from_dict(LossConfig, merged)


def _partial(path: Path, source: str, digest: str) -> dict | None:
    """An unfinished adaptation of the same start weights (path and content), or None."""
    from .models.registry import read_checkpoint

    if not path.exists():
        return None
    ckpt = read_checkpoint(path)
    if ckpt.get("start_weights") != source or ckpt.get("start_digest", "") != digest:
        logger.info(f"{path} started from other weights: starting over")
        return None
    return ckpt


def finished(ws: Path) -> bool:
    """The workspace holds a finished adaptation (``checkpoints/adapted.pt``)."""
    return (Workspace(ws).checkpoints / ADAPTED).exists()


def main(conf: PipelineConfig, ws: Path, overwrite: bool = False,
         executor: ExecutorConfig | Executor | None = None, plan: Plan | None = None) -> Path:
    """Adapt on the workspace's views; returns ``WS/checkpoints/adapted.pt``. ``executor``: local
    (default) or data-parallel on its workers (see the module docstring). ``plan``: the sizing `run`
    chose (``selfsup_sizing.plan_for``), applied to ``conf.selfsup``; with ``skip`` no adaptation."""
    from .pseudo import pseudo_root

    ws = Workspace(ws)
    target, partial = ws.checkpoints / ADAPTED, ws.checkpoints / PARTIAL
    if target.exists() and not overwrite:
        logger.info(f"{target} exists: skipping self-supervision (--overwrite to redo it)")
        return target
    if overwrite:
        partial.unlink(missing_ok=True)
        (ws.checkpoints / BEST).unlink(missing_ok=True)
        shutil.rmtree(pseudo_root(ws), ignore_errors=True)
    planned = {}
    if plan is not None:
        conf.selfsup = apply_plan(plan, conf.selfsup)
        planned = {"plan": {k: round(v, 3) if isinstance(v, float) else v for k, v in asdict(plan).items()}}
    with timed() as info, open_executor(executor) as ex:
        if plan is not None and plan.skip:
            result = _skip(conf, ws, target, plan.skip)
        elif ex.name == "local":
            result = _adapt(conf, ws, target, partial)
        else:
            result = _adapt_parallel(conf, ws, ex)
    if plan is not None:
        info["seconds"] = round(info["seconds"] + plan.calibrate_s, 3)
    ws.update_summary("selfsupervise", {**info, **result, **planned})
    dump_yaml(conf, ws.config_yaml)
    return target


def _skip(conf: PipelineConfig, ws: Workspace, target: Path, why: str) -> dict:
    """No adaptation: the start weights become ``adapted.pt`` (depth uses them), ``discarded`` = why."""
    from .models.registry import save_checkpoint

    w = load_weights(conf.selfsup.weights, conf.model, ws.checkpoints)
    conf.model = w.model_conf
    save_checkpoint(target, w.model, w.model_conf, 0, conf, start_weights=w.source, discarded=why)
    logger.info(f"self-supervision skipped, depth uses the start weights: {why}")
    return {"steps": 0, "skipped": why, "weights": w.source, "checkpoint": str(target)}


def _adapt_parallel(conf: PipelineConfig, ws: Workspace, ex: Executor) -> dict:
    """The adaptation on the executor's data-parallel workers; the driver's config takes rank 0's
    model section and notes (as a local run would change them)."""
    if conf.selfsup.pseudo_rounds > 0:
        logger.info("pseudo-label rounds run only locally (--executor local): adapting on the workers "
                    "without them")
        conf.selfsup = replace(conf.selfsup, pseudo_rounds=0)
    out = ex.data_parallel(_adapt_rank, (conf, ws))
    conf.model = from_dict(ModelConfig, out["model"])
    conf.notes += [n for n in out["notes"] if n not in conf.notes]
    return {**out["summary"], "workers": out["workers"], "executor": ex.name}


def _adapt_rank(arg: tuple[PipelineConfig, Workspace], group: Group) -> dict:
    """One worker of a data-parallel adaptation (``Executor.data_parallel``)."""
    conf, ws = arg
    summary = _adapt(conf, ws, ws.checkpoints / ADAPTED, ws.checkpoints / PARTIAL, group)
    return {"summary": summary, "model": to_dict(conf.model), "notes": conf.notes, "workers": group.size}


@dataclass
class _GroupBudget(Budget):
    """A budget all ranks agree on: exhausted everywhere as soon as on one rank."""

    group: Group = SOLO

    def exhausted(self) -> bool:
        return self.group.any(super().exhausted())


def _group_step(t: Trainer, group: Group, batch: dict) -> dict[str, float]:
    """``Trainer.step`` in a data-parallel group: gradients averaged over the ranks before Adam; a
    loss that is not finite on one rank skips the step on all."""
    t.train_mode()
    loss, terms = t.loss(batch)
    t.optimizer.zero_grad(set_to_none=True)
    if group.any(not bool(torch.isfinite(loss))):
        t.skipped += 1
        logger.warning(f"step {batch.get('step')}: loss is not finite on some worker, no update")
    else:
        loss.backward()
        group.average_gradients(t.model.parameters())
        t.optimizer.step()
    group.average_buffers(t.model)
    t.scheduler.step()
    return {k: float(v) for k, v in terms.items()}


def _sweep_kernels(conf: PipelineConfig, ws: Workspace) -> bool:
    """The depth stage's choice of compiled sweep kernels for this scene, for the adaptation's inference
    passes too (the loss before and after): otherwise the loss before compiled them on 160×128 crops,
    ~17 s of a 30-view scene's adaptation, where its depth stage stays eager."""
    from .depth import scene_uses_compiled_kernels
    from .scene import Scene

    return scene_uses_compiled_kernels(conf.model, conf.depth, Scene.from_json(ws.scene_json).views)


def _statistics_step(t: Trainer, group: Group, batch: dict) -> dict[str, float]:
    """``selfsup.update`` 'statistics': the network's forward pass in training mode without gradients,
    so its batch norms' running statistics move to the scene's crops and no weight changes (in a
    data-parallel group the statistics are averaged over the ranks)."""
    t.train_mode()
    with torch.no_grad():
        _, terms = t.loss(batch)
    group.average_buffers(t.model)
    return {k: float(v) for k, v in terms.items()}


class _Adaptation:
    """The state of one adaptation: trainer, data, budget, log, progress checkpoints."""

    def __init__(self, conf: PipelineConfig, ws: Workspace, partial: Path, group: Group = SOLO) -> None:
        sc, tc = conf.selfsup, conf.train
        self.conf, self.ws, self.partial, self.group = conf, ws, partial, group
        self.rounds = adaptation_rounds(sc.steps, sc.pseudo_rounds, sc.pseudo_teacher)  # (checked first)
        if not 0.0 <= sc.wise_share <= 1.0:  # (checked before any step)
            raise PatchreconError(f"selfsup.wise_share must lie in [0, 1], got {sc.wise_share}")
        self.scene = read_workspace(ws.root)
        self.t, start = _trainer(conf, ws)
        _sweep_kernels(conf, ws)
        self.source, self.digest = start.source, start.digest
        self.start_state = _copy_state(self.t.model)
        if sc.update not in ("weights", "statistics"):
            raise PatchreconError(f"selfsup.update must be 'weights' or 'statistics', got '{sc.update}'")
        if sc.update == "statistics":
            self.t.step = bind(_statistics_step, self.t, group)
        elif group.size > 1:
            self.t.step = bind(_group_step, self.t, group)
        self.args = (tc.num_sources, sc.height, sc.width, sc.max_image_size, tc.seed)
        self.evalset = MVSDataset([self.scene], *self.args, random=False)
        self.items = eval_items(len(self.evalset), sc.eval_views)
        ckpt = _partial(partial, self.source, self.digest)
        self.start, spent = 0, 0.0
        if ckpt is not None:
            restore_state(ckpt, self.t)
            self.start, spent = int(ckpt["step"]), float(ckpt["elapsed_s"])
            logger.info(f"continuing the adaptation at step {self.start} ({spent / 60:.1f} min spent)")
        self.budget = _GroupBudget(sc.max_minutes, spent_s=spent, group=group)
        resumed = ckpt is not None
        self.before = float(ckpt["loss_before"]) if resumed else self.t.evaluate(self.evalset, self.items)
        ws.logs.mkdir(parents=True, exist_ok=True)
        name = "selfsup_log.csv" if group.rank == 0 else f"selfsup_log.rank{group.rank}.csv"
        self.log = CsvLog(ws.logs / name, keep_below=self.start if ckpt is not None else None)
        self.extra = {"start_weights": self.source, "start_digest": self.digest, "loss_before": self.before}
        self.stop, self.verdict, self.best_state = None, "", None
        if sc.validate and group.size == 1:
            self._start_validation(ckpt)
        elif sc.validate:
            logger.info("validation runs only locally: adapting on the workers without it")
        self.budget.t0 = time.perf_counter()  # the minutes are the steps' (and their checks'), not the setup

    def _start_validation(self, ckpt: dict | None) -> None:
        """The validation views and the early-stop state (the start weights' share, or the resumed)."""
        from .scene import Scene
        from .selfsup_validation import EarlyStop, Validation

        self.val = Validation(self.conf, self.ws, Scene.from_json(self.ws.scene_json))
        if ckpt is not None and "early_stop" in ckpt:
            self.stop = EarlyStop(**ckpt["early_stop"])
            if self.stop.best_step > 0 and (self.ws.checkpoints / BEST).exists():
                from .models.registry import read_checkpoint

                self.best_state = read_checkpoint(self.ws.checkpoints / BEST)["model"]
        else:
            score = self.val(self.t.model, self.t.device)
            self.stop = EarlyStop(score, self.conf.selfsup.val_patience, sfm_before=self.val.last_sfm)
        self.extra["early_stop"] = self.stop.state()

    def validate(self, step: int) -> str:
        """One check at ``step``: the best weights kept, the verdict ('stop', 'discard') set."""
        from .models.registry import save_checkpoint

        score = self.val(self.t.model, self.t.device)
        verdict = self.stop.update(step, score, self.val.last_sfm)
        sfm = (f"; SfM points within 1 %: {self.val.last_sfm:.2%} (start {self.stop.sfm_before:.2%})"
               if np.isfinite(self.stop.sfm_before) else "")
        logger.info(f"validation at step {step}: {score:.2%} of the pixels confirmed (start "
                    f"{self.stop.before:.2%}, best {self.stop.best:.2%} at step {self.stop.best_step}){sfm}")
        if verdict == "better":
            self.best_state = _copy_state(self.t.model)
            save_checkpoint(self.ws.checkpoints / BEST, self.t.model, self.conf.model, step)
        elif verdict in ("stop", "discard"):
            self.verdict = verdict
        self.extra["early_stop"] = self.stop.state()
        self.checkpoint(step)
        return verdict

    def keep_best(self, step: int) -> tuple[int, str]:
        """After the last step: a last check, then the best weights (or the start's) into the model
        → (step of the weights kept, why they are the start weights or '')."""
        if self.stop is None:
            return step, ""
        if not self.verdict and self.stop.history[-1][0] < step:
            self.validate(step)
        (self.ws.checkpoints / BEST).unlink(missing_ok=True)
        if self.stop.best_step == 0:
            self.t.model.load_state_dict(self.start_state)
            checks = ", ".join(f"{v:.2%}" for _, v in self.stop.history[1:]) or "none"
            sfm = ", ".join(f"{v:.2%}" for _, v in self.stop.sfm_history)
            guard = (f" (SfM points within 1 %: {sfm}, start {self.stop.sfm_before:.2%}; a check gains only "
                     f"if they do not fall)" if sfm else "")
            return 0, (f"validation: no check ({checks} of the pixels confirmed) beat the start weights' "
                       f"{self.stop.before:.2%}{guard}")
        if self.best_state is not None and self.stop.best_step < step:
            self.t.model.load_state_dict(self.best_state)
        return self.stop.best_step, ""

    def checkpoint(self, step: int) -> None:
        if self.group.rank == 0:
            save_state(self.partial, self.t, self.conf, step, self.budget.elapsed(), **self.extra)

    def labels(self, r: int, start: int, labelled: bool) -> tuple[dict | None, dict]:
        """Round ``r``'s pseudo-labels as the dataset wants them (None for a photometric round)."""
        if not labelled:
            return None, {}
        from .pseudo import label_key, make_labels

        key = label_key(r, self.source, self.digest, start, self.conf)
        files, summary = make_labels(self.conf, self.ws, self.t.model, self.t.device, key)
        return {(0, i): p for i, p in files.items()}, {"round": r, **summary}

    def run(self) -> tuple[int, dict, list[dict]]:
        """Every round from the resumed step on → (step reached, last terms, label summaries)."""
        step, terms, rounds, plan = self.start, {}, [], self.rounds
        for r, (a, b, labelled) in enumerate(plan, start=1):
            if step >= b:
                continue
            if self.budget.exhausted() or self.verdict:
                break
            pseudo, summary = self.labels(r, a, labelled)
            rounds += [summary] if summary else []
            dataset = MVSDataset([self.scene], *self.args, pseudo=pseudo)
            label = f"adapt {r}/{len(plan)}" if len(plan) > 1 else "adapt"
            batches = StepBatches(dataset, 1, self.conf.train.seed + self.group.rank)
            step, terms = self.steps(batches, a, step, b, label)
        return step, terms, rounds

    def steps(self, batches: StepBatches, first: int, step: int, stop: int, label: str) -> tuple[int, dict]:
        """``run_steps`` of the round [``first``, ``stop``) from ``step`` on, in pieces that end at its
        validation steps (every ``val_every`` steps from its start, by default once: at its end)."""
        sc = self.conf.selfsup
        every = (sc.val_every or check_every(stop - first)) if self.stop is not None else 0
        terms = {}
        while step < stop and not self.verdict:
            end = min(stop, first + ((step - first) // every + 1) * every) if every > 0 else stop
            step, terms = run_steps(self.t, batches, step, end, self.budget, self.log, self.checkpoint, label,
                                    sc.checkpoint_every)
            if step < end:  # the time budget
                break
            if step == stop and sc.wise_share != 0:
                self.wise(sc.wise_share)
            if every > 0:
                self.validate(step)
        return step, terms

    def wise(self, share: float) -> None:
        """The model's floating-point weights ← ``share`` × the start's + (1 − ``share``) × its own."""
        with torch.no_grad():
            for k, v in self.t.model.state_dict().items():
                if v.is_floating_point():
                    v.lerp_(self.start_state[k].to(v.dtype), share)
        logger.info(f"weights moved {share:.0%} of the way back to the start (selfsup.wise_share)")


def _copy_state(model: torch.nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _adapt(conf: PipelineConfig, ws: Workspace, target: Path, partial: Path, group: Group = SOLO) -> dict:
    """The adaptation itself (see the module docstring); returns the summary entry."""
    sc = conf.selfsup
    a = _Adaptation(conf, ws, partial, group)
    logger.info(f"self-supervising on {len(a.evalset)} views from {a.source}: ≤ {sc.steps} steps, "
                f"≤ {sc.max_minutes:g} min, {sc.width}x{sc.height} crops, {sc.pseudo_rounds} pseudo-label "
                f"rounds; loss before {a.before:.4f}")
    step, terms, rounds = a.run()
    kept, discarded = a.keep_best(step)
    after = a.t.evaluate(a.evalset, a.items)
    extra = {**a.extra, "discarded": discarded} if discarded else a.extra
    if group.rank == 0:
        save_state(target, a.t, conf, kept, a.budget.elapsed(), loss_after=after, **extra)
        partial.unlink(missing_ok=True)
    logger.info(f"adapted {step} steps ({format_terms(terms)}): loss {a.before:.4f} → {after:.4f} → {target}")
    if discarded:
        logger.info(f"self-supervision discarded, depth uses the start weights: {discarded}")
    out = {"steps": step, "loss_before": round(a.before, 5), "loss_after": round(after, 5),
           "weights": a.source, "views": len(a.scene), "checkpoint": str(target)}
    if a.stop is not None:
        out.update(kept_step=kept, stopped=a.verdict or ("time" if a.budget.exhausted() else "steps"),
                   validation=a.stop.history)
    if discarded:
        out["discarded"] = discarded
    if rounds:
        out["pseudo_rounds"] = rounds
    return out
