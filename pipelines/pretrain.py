"""Recipe for the shipped default checkpoint: unsupervised training (never GT depth) on many
synthetic scenes of every preset plus the real scenes of ../shared/data, then export into
``patchrecon/weights/default.pt`` with its provenance. Resumable: rerun the same command.

    .venv/bin/python pipelines/pretrain.py --out runs/pretrain --minutes 60            # CPU
    .venv/bin/python pipelines/pretrain.py --out runs/pretrain --minutes 9 --device cuda
    .venv/bin/python pipelines/pretrain.py --out runs/r1 --init default --teacher default --finetune \
        --set train.max_steps=200 --no-export                 # a pseudo-label round (teacher → student)
    .venv/bin/python pipelines/pretrain.py --out runs/w50 --soup runs/r1 --start-share 0.5
                                  # halfway back to the round's start (WiSE-FT), exported: the default
    .venv/bin/python pipelines/pretrain.py --out runs/pretrain --export-only            # copy weights
    .venv/bin/python pipelines/pretrain.py --out runs/pretrain --export-only --no-export \
        --card runs/card/heldout.md runs/card/ablation.md                              # card only

Curriculum (recorded in the model card): one stage at a fixed crop; scenes are generated once into
OUT/data/ (held-out evaluation scenes use other seeds, see ``EVAL_SEEDS``).
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from patchrecon.config import PipelineConfig, replace_path, to_dict  # noqa: E402
from patchrecon.errors import PatchreconError  # noqa: E402
from patchrecon.log import logger, setup_logging  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
TRAIN_PRESETS = ("rich", "weak", "lighting", "specular", "noisy", "facade", "facade_weak", "hard")
TRAIN_SEEDS = (11, 12)
EVAL_SEEDS = (901, 902)
"""Seeds of the held-out evaluation scenes of eval_default.py: never used for training. The
fine-tuning rounds were selected on seed 931 and reported on seed 932 (pipelines/eval_depth.py);
stop 23's, the shipped one, was selected on 931 and 932 and reported on 991."""
TRAINED_SEEDS = tuple(range(11, 19))
"""Every synthetic seed a shipped generation trained on (generations 1–2: TRAIN_SEEDS; generation 3:
``--seeds 11 … 18``): eval_depth.py refuses them as held-out scenes."""
HELD_OUT_SEEDS = EVAL_SEEDS + (931, 932, 991, 992, 993, 994, 995, 996)
"""Every seed a held-out table of the model card used or keeps for later (eval_default.py's, then
eval_depth.py's selection seeds 931/932 and report seeds 99x): ``--seeds`` refuses them."""
FINETUNE = ["train.lr=0.00025", "loss.w_smooth=0.1", "loss.smooth_norm=mean", "selfsup.pseudo_complete=true"]
"""A pseudo-label round on top of trained weights (``--init W --teacher W --finetune``, 200 steps).
First measured (not shipped; the shipped round is stop 23's, below): from the default checkpoint,
on held-out synthetic scenes (8 presets, 8 views 320×240; selection seed 931 → report seed 932)
depth within 1 % 0.468 → 0.484 (round 1) → 0.487 (round 2) [932: 0.472 → 0.485 → 0.489], weak
pixels 0.162 → 0.177 → 0.183, F@2 0.295 → 0.310 →
0.316; ablation on 931 (200 steps each): same objective 0.470, + pseudo-labels 0.483, + smoothness
(λ4 0.1, depth / its mean; no collapse from trained weights) 0.476, both 0.484. But on the real
scenes, whose photos are in the training set, the share of SfM observations the depth maps meet
within 1 % fell: templeSR 0.768 → 0.755 → 0.737, dinoSR 0.744 → 0.633 (round 2), and already 0.688
with the same objective and no new term — so the default checkpoint stays the base one. Not the rate
alone: at lr 5e-5 with the photo-textured presets added (one round, 200 steps) dinoSR still fell to
0.656 (templeSR 0.764; synthetic 931 within 1 % 0.479, F@2 0.292).

Later (stop 20), with the refinement on in the depth stage and labels from the finished maps
(``selfsup.pseudo_complete``: rich labels within 1 % 0.958 → 0.991), 200 steps from the default,
judged after the whole depth stage — held-out synthetic seed 931 (within 1 % / weak / F@2), SfM
agreement on templeSR / dinoSR, Sceaux (never trained on) lower-third coverage and held-out photo
100_7103 (coverage / PSNR):
default 0.566 / 0.294 / 0.454, 0.937 / 0.898, 0.522, 0.349 / 22.08 dB;
completed labels 0.586 / 0.339 / 0.467 (better on all 8 presets), 0.925 / 0.888;
refinement-only labels (planes off) 0.579 / 0.316 / 0.472, 0.925 / 0.883;
real scenes ×3 (``--real-repeat 3``) 0.571 / 0.326 / 0.487 (worse on 6 of 8 presets' within 1 %, the
gain is the weak preset's), 0.931 / 0.912, 0.455, 0.352 / 22.70 dB;
its round 2 0.575 / 0.321 / 0.482, 0.924 / 0.905;
real scenes only 0.499 / 0.161 / 0.425, 0.901 / 0.916;
features frozen (``train.freeze=[features]``, the regularisers alone) 0.562 / 0.277 / 0.450, 0.929 /
0.897; the same with real scenes ×3 0.574 / 0.319 / 0.461, 0.919 / 0.913.
None wins everywhere (synthetic gains cost the real scenes, real weight costs the synthetic presets
and Sceaux's ground), so the default stays.

Stop 21, the real scenes at their size (fresh data, same recipe, 200 steps from the default; the base
workspaces rebuilt, so the default's real figures moved): default 0.572 / 0.298 / 0.458, templeSR /
dinoSR 0.942 / 0.929, Sceaux lower third 0.528 (3.38M points);
completed labels again (r1c) 0.586 / 0.330 / 0.466 (+0.014 ± 0.008 within 1 %, F@2 +0.009 ± 0.003,
7/8 presets), 0.939 / 0.910, 0.524 (3.50M); fused templeSR 312k → 306k, dinoSR 605k → 577k points
(inside the silhouettes unchanged);
the real scenes at 640 px (``--real-max-size 640``, ``train.max_image_size=640``: the depth stage's
size for them) 0.576 / 0.310 / 0.469 (within 1 % +0.004 ± 0.007, the gain the weak preset's alone),
0.942 / 0.930, but Sceaux 0.483 (3.12M);
both sizes (``--real-max-size 400 640``) 0.563 / 0.283 / 0.475 (within 1 % lower on 8/8), 0.942 /
0.932. The real scenes at their own size keep their depths, and cost the synthetic presets and
Sceaux's ground as weight on them did before.
The soup of r1c and the 640-px run (``--soup``, their mean weights) on 931: 0.590 / 0.347 / 0.466
(F@2 +0.009 ± 0.003, 7/8), templeSR / dinoSR 0.939 / 0.927 (−0.002 each). On the report seed 991,
never used to choose: old 0.555 / 0.262 / 0.459, soup 0.577 / 0.330 / 0.464 — within 1 % +0.021 ±
0.022 (4/8 presets), F@2 +0.006 ± 0.011 (3/8): the weak preset gains 0.385 → 0.558 (F@2 0.254 →
0.332), facade_weak 0.413 → 0.445, while rich, specular, noisy and hard lose up to 0.02 (hard's
F@2 0.163 → 0.138). A gain on weak texture only, within the noise elsewhere: the default stays.

Stop 23 — **shipped**. With the planes pass resting a blank region's plane on its edge band (stop
22), the completed labels of blank floors are right, and the same round (r9: 200 steps, 7.6 min,
after 10 min of labelling; ``selfsup.pseudo_complete`` now in FINETUNE) gained on every held-out
seed, within 1 % / weak / F@2 (8 presets each): 931 0.590 / 0.352 / 0.483 → 0.603 / 0.380 / 0.502
(within 1 % +0.014 ± 0.003, 8/8 presets; F@2 8/8), 932 0.603 / 0.371 / 0.504 → 0.614 / 0.395 /
0.509 (+0.011 ± 0.006, 7/8), report seed 991 0.589 / 0.362 / 0.488 → 0.605 / 0.402 / 0.500 (+0.016
± 0.010, 8/8) — the textured presets too (rich +0.002…+0.009), which no earlier round did. Training
seed 1 instead of 0: 931 0.601 / 0.387 / 0.499, 932 0.614 / 0.412 / 0.524. On the real scenes
(stop 21's workspaces, no adaptation) templeSR 0.942 → 0.947 of the SfM observations within 1 %,
but dinoSR 0.926 → 0.908 and Sceaux's lower third (never trained on) 0.527 → 0.511 (3.37M → 3.55M
points). Halfway back to its start (``--soup r9 --start-share 0.5``, WiSE-FT) keeps most of the
synthetic gain and none of the real losses: 931 0.602 / 0.378 / 0.494, 932 0.614 / 0.397 / 0.512,
991 0.592 / 0.367 / 0.496 (the weak preset's single scene 0.595 → 0.579, the other 7 up), templeSR
0.946, dinoSR 0.922, Sceaux 0.537 (3.47M points): that is the default now; its card has the
ablation (each term off) and the table of the adaptation steps. Teacher → student → round 2 (r9b:
r9 labels again and trains 200 more steps from itself): 931 0.590 → 0.603 → 0.611 (weak 0.352 →
0.380 → 0.402, F@2 0.483 → 0.502 → 0.500), 932 0.603 → 0.614 → 0.619 (F@2 0.504 → 0.509 → 0.519);
not yet measured on 991 or the real scenes, so not shipped.

Stop 29, round 2 from the shipped default (teacher and start the default, labels from today's depth
stage: 19 scenes, 171 views, made and labelled in 6.4 min; 200 steps; then ``--soup --start-share 0.5``),
held-out, no adaptation, within 1 % / weak / F@2 (8 presets): report seed 991 default 0.6104 /
0.4239 / 0.5107 → 0.6141 / 0.4284 / 0.5175 (+0.0037, 7/8), but with training seed 1 0.6072 / 0.4179
/ 0.5147 (−0.0031, 1/8; the hard preset alone 0.203 against 0.178); the round alone 0.6135 / 0.4216
/ 0.5160; the soup of both seeds (0.5 default + 0.25 + 0.25) 0.6115 / 0.4245 / 0.5132 (+0.0012,
5/8). Selection seed 931: default 0.6229 / 0.4408 / 0.5319, seed 0 0.6276 / 0.4520 / 0.5321, the
two-seed soup 0.6261 / 0.4503 / 0.5294. The two training seeds differ by more than the round gains,
so it is not shipped (real scenes not measured).

Stop 33 — **shipped** (generation 3). The same round from the default of the time (generation 2) on
8 scenes per synthetic preset (``--seeds 11 … 18``: 64 + 3 real scenes, 555 views; labelled in 23
min) for 600 steps (41.6 min at one thread), then ``--soup --start-share 0.5``; nothing else tried.
Held-out, no adaptation, 991–993 (24 scenes, fp32 AVX2), within 1 % / weak / F@2: generation 1
0.6173 / 0.4446 / 0.5220, generation 2 0.6198 / 0.4449 / 0.5252, this 0.6254 / 0.4570 / 0.5306
(+0.0082 ± 0.0023 over generation 1, 20/24; +0.0056 ± 0.0021 over generation 2), training seed 1
0.6266 / 0.4596 / 0.5331 (noise 0.0012 / 0.0026 / 0.0026). Real scenes: templeSR 0.950 → 0.940 of
the SfM observations within 1 %, Sceaux's lower third 0.523 → 0.520 (3.47M → 3.34M points). Scenes and
steps changed together (an epoch stays about one pass): which of the two carries the gain was not
separated. With 16 synthetic scenes the two training seeds had differed by more than a round gained;
with 64 they differ by a fifth of it.

Stop 34, the same round again from generation 3 (teacher and start) on twice its scenes (``--seeds
11 … 26``: 128 synthetic + 3 real, 1067 views; labelled in 61 min beside an evaluation) for 1150
steps (38.5 min at two threads), then ``--soup --start-share 0.5``; chosen before any measurement,
nothing else tried. Held-out 991–993 (24 scenes, no adaptation, fp32 AVX2), within 1 % / weak / F@2:
0.6256 / 0.4527 / 0.5349 against generation 3's 0.6254 / 0.4570 / 0.5306: +0.0002 ± 0.0015 (16/24),
−0.0043 ± 0.0042 on the weak pixels (3/9; facade_weak 0.563 → 0.552) and +0.0043 ± 0.0024 F@2
(16/24), where generation 3's two training seeds differ by 0.0012 / 0.0026 / 0.0026; against its
training seed 1 −0.0010 / −0.0069 / +0.0017. Real scenes: templeSR 0.9402 → 0.9433 of the SfM
observations within 1 %, dinoSR 0.982 → 0.951 (generation 3's seed 1: 0.951), Sceaux's lower
third 0.5200 → 0.5199 (3.34M → 3.57M points). Twice the scenes buy F@2 alone and cost the weakly
textured pixels the project is for: not shipped. Generation 3's step came from a round on 4× the
scenes of generation 2; this third round, on twice generation 3's scenes, does not repeat it."""
REAL = ("middlebury_templeSR", "middlebury_dinoSR", "strecha_fountain_p11")
DEFAULT_OUT = REPO / "patchrecon" / "weights" / "default.pt"
EXPORTED = ("model", "model_conf", "step", "config", "kind")
"""What an exported checkpoint keeps of a run's (no optimiser state)."""

TRAIN_SET = [
    # 2 CPU cores: small crops (a 288x224 fp32 step takes ~25 s here, a 160x128 one a few seconds).
    "train.height=128", "train.width=160", "train.max_image_size=320", "train.batch_size=1",
    # bf16 training runs (models/cpu_conv.py computes the 3D weight gradients in fp32: oneDNN's bf16
    # ones abort with torch 2.13) but was not faster at 160x128 (3.05 vs 2.92 s a step, 1 thread).
    "train.bf16=false",
    "train.num_sources=4", "train.checkpoint_every=100",
    # VGG on full-size images is ~3x the rest of a CPU step, and the only VGG here is HED's
    # edge-tuned one: the recipe trains without it (λ5 = 0) and says so in the model card.
    "loss.w_feature=0.0",
    # Smoothness slows the first steps from random init (within-1 % on a held-out rich scene after 200
    # steps: 0.43 without, 0.39 with λ4 = 0.01 at smooth_depth_scale 2): pretraining leaves it to the
    # per-scene self-supervision, which uses the default λ4.
    "loss.w_smooth=0.0",
    # ~170 samples per epoch here: the paper's "halve every 2 epochs" (13k DTU steps) would decay the
    # rate to nothing within the CPU budget; every 4 epochs gives ~3 halvings in 2000 steps.
    "train.lr_halve_every=4",
]


def synthetic_scenes(root: Path, views: int, width: int, height: int, textures: Path | None = None,
                     presets: tuple[str, ...] = TRAIN_PRESETS,
                     seeds: tuple[int, ...] = TRAIN_SEEDS) -> list[Path]:
    """Generate (once) one scene per (preset, seed) into root/syn_<preset>_<seed>, then make it a
    workspace like a user's (root/ws_<preset>_<seed>: its GT cameras + sparse points → views), so
    training sees depth ranges from sparse points, not the generator's exact GT depth ranges.
    With ``textures`` (a folder of photos) the photo-textured presets (PHOTO_PRESETS) are added;
    ``seeds``: the scenes of each preset (never a held-out evaluation seed)."""
    from patchrecon.synthetic import PHOTO_PRESETS

    presets = tuple(presets) + (tuple(PHOTO_PRESETS) if textures is not None else ())
    return [synthetic_workspace(root, preset, seed, views, width, height, textures)[1]
            for preset in presets for seed in seeds]


def synthetic_workspace(root: Path, preset: str, seed: int, views: int, width: int, height: int,
                        textures: Path | None = None) -> tuple[Path, Path]:
    """(scene root/syn_<preset>_<seed>, workspace root/ws_<preset>_<seed>), each made once;
    ``textures`` is the photo folder of the photo-textured presets (``needs_texture_dir``)."""
    from patchrecon import sfm
    from patchrecon import views as views_stage
    from patchrecon.config import SfMConfig, ViewsConfig
    from patchrecon.synthetic import generate, needs_texture_dir

    scene = generate(preset, root / f"syn_{preset}_{seed}", seed=seed, num_views=views, width=width,
                     height=height, texture_dir=textures if needs_texture_dir(preset) else None)
    ws = root / f"ws_{preset}_{seed}"
    if not (ws / "scene.json").exists():
        sfm.main(SfMConfig(), scene / "images", ws, sparse=scene / "gt_colmap")
        views_stage.main(ViewsConfig(), ws)
    return scene, ws


def real_scenes(root: Path, sizes: list[int]) -> list[Path]:
    """Workspaces of the real scenes with GT cameras (sfm --cameras, views) at each longest side of
    ``sizes`` (one size: root/real_<name>; several: root/real_<name>_<size>, the same photos at each
    scale); skipped when absent."""
    from patchrecon import sfm, views
    from patchrecon.config import SfMConfig, ViewsConfig

    out = []
    for name in REAL:
        src = SHARED / name
        if not (src / "images").is_dir() or not (src / "gt_colmap").is_dir():
            logger.warning(f"{src} not available: not used for training")
            continue
        for size in dict.fromkeys(sizes):  # a size given twice is one workspace
            ws = root / (f"real_{name}" if len(set(sizes)) == 1 else f"real_{name}_{size}")
            sfm.main(SfMConfig(max_image_size=size), src / "images", ws, cameras=src / "gt_colmap")
            views.main(ViewsConfig(), ws)
            out.append(ws)
    return out


def train_config(device: str, minutes: float, epochs: int, extra: list[str] | None = None) -> PipelineConfig:
    """The recipe (TRAIN_SET) with ``extra`` ``key=value`` overrides on top (ablations, fine-tuning)."""
    from patchrecon.cli.app import build_config

    conf = build_config("default", None, TRAIN_SET + list(extra or []))
    replace_path(conf, "train.device", device)
    replace_path(conf, "train.max_minutes", float(minutes))
    replace_path(conf, "train.epochs", int(epochs))
    return conf


def label_scenes(conf: PipelineConfig, data: list[Path], teacher: str) -> dict:
    """Teacher → student: pseudo-labels of every training workspace by the ``teacher`` network
    (``patchrecon.pseudo.make_labels`` at the training image size; a finished pass is reused).
    Returns the per-scene label summaries."""
    import dataclasses

    from patchrecon.pseudo import label_key, make_labels
    from patchrecon.runtime import load_weights, setup_device
    from patchrecon.workspace import Workspace

    device = setup_device(conf.train.device, conf.train.num_threads)
    w = load_weights(teacher, conf.model)
    model = w.model.to(device).eval()
    lconf = dataclasses.replace(conf, selfsup=dataclasses.replace(conf.selfsup,
                                                                  max_image_size=conf.train.max_image_size))
    key = label_key(1, w.source, w.digest, 0, lconf)
    out = {}
    for ws in data:
        _, summary = make_labels(lconf, Workspace(ws), model, device, key)
        out[ws.name] = summary
    return out


def export(run: Path, target: Path = DEFAULT_OUT) -> Path:
    """Copy the run's last checkpoint (weights, configs, step only: no optimiser) to ``target``."""
    import torch

    from patchrecon.workspace import atomic_path

    ckpt = torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)
    keep = {k: ckpt[k] for k in EXPORTED if k in ckpt}
    keep["model"] = {k: v.to(torch.float32) for k, v in keep["model"].items()}
    keep["provenance"] = provenance(run, ckpt)
    with atomic_path(target) as tmp:
        torch.save(keep, tmp)
    logger.info(f"exported step {keep['step']} → {target} ({target.stat().st_size / 1e6:.1f} MB)")
    return target


def soup(runs: list[Path], out: Path, command: str, start_share: float = 0.0) -> Path:
    """The mean of several runs' last weights (a model soup: fine-tunes of one start averaged, as in
    Wortsman et al. 2022) written as the run OUT (OUT/checkpoints/last.pt, OUT/pretrain.json), so it is
    exported and carded like any run. The runs must start from the same weights and have the same
    parameters; each one's provenance is kept as an ``ingredient``. Its step and wall time are the
    ingredients' sums (the training it took).

    ``start_share`` > 0 interpolates towards the start (WiSE-FT, Wortsman et al. 2022): share · start +
    (1 − share) · mean of the runs; one run is then enough."""
    import torch

    missing = [str(r) for r in runs if not (r / "checkpoints" / "last.pt").is_file()]
    if missing:
        raise PatchreconError(f"--soup: no checkpoints/last.pt in {', '.join(missing)}")
    ckpts = [torch.load(r / "checkpoints" / "last.pt", map_location="cpu", weights_only=False) for r in runs]
    provs = [provenance(r, c) for r, c in zip(runs, ckpts, strict=True)]
    starts = {init_of(q) for q in provs}
    if len(runs) < (1 if start_share > 0 else 2) or len(starts) != 1 or "" in starts:
        raise PatchreconError(f"--soup needs two or more runs fine-tuned from one start, or one with "
                              f"--start-share (starts: {sorted(starts)})")
    if not 0 <= start_share < 1:
        raise PatchreconError(f"--start-share must be in [0, 1), not {start_share}")
    models = [c["model"] for c in ckpts]
    if start_share > 0:
        start = Path(starts.pop())
        if not start.is_file():
            raise PatchreconError(f"--start-share: the runs' start {start} does not exist")
        if not same_generation(provenance_of(start), provs[0].get("parent") or {}):
            raise PatchreconError(f"--start-share: {start} is no longer the weights the runs started "
                                  f"from (replaced since, e.g. by an export)")
        models.append(torch.load(start, map_location="cpu", weights_only=False)["model"])
    keys = set(models[0])
    if any(set(m) != keys or any(m[k].shape != models[0][k].shape for k in keys) for m in models):
        raise PatchreconError("--soup: the runs' networks have different parameters")
    share = [(1 - start_share) / len(ckpts)] * len(ckpts) + ([start_share] if start_share > 0 else [])
    mean = {k: sum(w * m[k].float() for w, m in zip(share, models, strict=True)) if v.is_floating_point()
            else v for k, v in models[0].items()}
    merged = {**{k: ckpts[0][k] for k in EXPORTED if k in ckpts[0]}, "model": mean,
              "step": sum(int(c.get("step", 0)) for c in ckpts),
              "elapsed_s": sum(float(c.get("elapsed_s", 0.0)) for c in ckpts)}
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    torch.save(merged, out / "checkpoints" / "last.pt")
    first = provs[0]
    record = {"command": command, "train_set": first.get("train_set", []), "teacher": first.get("teacher"),
              "data": list(dict.fromkeys(d for q in provs for d in q.get("data", []))),
              "real_repeat": first.get("real_repeat", 1), "machine": first.get("machine"),
              "parent": first.get("parent", {}), "start_share": start_share,
              "ingredients": [{k: v for k, v in q.items() if k != "parent"} for q in provs]}
    (out / "pretrain.json").write_text(json.dumps(record, indent=2))
    logger.info(f"soup of {len(runs)} run(s) → {out / 'checkpoints' / 'last.pt'}")
    return out / "checkpoints" / "last.pt"


def same_generation(a: dict, b: dict) -> bool:
    """Whether two provenances name the same weights (their command, steps and wall time)."""
    return all(a.get(k) == b.get(k) for k in ("command", "step", "elapsed_s"))


def provenance(run: Path, ckpt: dict) -> dict:
    """Where the weights came from: recipe, data, steps, wall time, machine, last loss terms, and for
    a run started from other weights (``train.init_weights``) theirs as ``parent`` (the lineage,
    recorded in OUT/pretrain.json when the run starts)."""
    info = json.loads((run / "pretrain.json").read_text()) if (run / "pretrain.json").exists() else {}
    info.pop("config", None)  # the full config is in the checkpoint itself
    info.update({"step": int(ckpt.get("step", 0)), "elapsed_s": float(ckpt.get("elapsed_s", 0.0)),
                 "last_terms": last_terms(run / "train_log.csv")})
    init = init_of(info)
    if "parent" not in info and init and Path(init).exists():  # a run recorded before its start's lineage
        info["parent"] = provenance_of(Path(init))
    return info


def init_of(prov: dict) -> str:
    """The start weights of a run (``train.init_weights`` among its overrides), '' from random init."""
    key = "train.init_weights="
    return next((s[len(key):] for s in prov.get("train_set", []) if s.startswith(key)), "")


def provenance_of(weights: Path) -> dict:
    """The provenance of a checkpoint: an exported one carries it; a run's own (``RUN/checkpoints/*.pt``)
    is rebuilt from its run folder."""
    import torch

    ckpt = torch.load(weights, map_location="cpu", weights_only=False)
    if "provenance" in ckpt:
        return ckpt["provenance"]
    return provenance(weights.parent.parent, ckpt)


def lineage(prov: dict) -> list[dict]:
    """The generations of a checkpoint, first trained first."""
    out = []
    while prov:
        out.append(prov)
        prov = prov.get("parent") or {}
    return out[::-1]


def lineage_table(prov: dict) -> str:
    """Markdown: one row per generation (command, steps, wall time, teacher, real-scene weight)."""
    rows = ["| generation | command | steps | wall time | teacher | real scenes × |",
            "|---|---|---|---|---|---|"]
    for n, g in enumerate(lineage(prov), 1):
        teacher = Path(g["teacher"]).name if g.get("teacher") else "–"
        minutes = g.get("elapsed_s", 0) / 60
        rows.append(f"| {n} | `{g.get('command', '?')}` | {g.get('step')} | {minutes:.1f} min | {teacher} | "
                    f"{g.get('real_repeat', 1)} |")
    return "\n".join(rows)


def last_terms(log: Path, window: int = 50) -> dict:
    """Mean of every logged term over the last ``window`` steps of train_log.csv."""
    if not log.exists():
        return {}
    with open(log) as f:
        rows = list(csv.DictReader(f))[-window:]
    if not rows:
        return {}
    keys = [k for k in rows[0] if k not in ("step", "epoch", "lr", "seconds", "time")]
    out = {}
    for k in keys:
        vals = [float(r[k]) for r in rows if r.get(k) not in (None, "", "nan")]
        if vals:
            out[k] = round(sum(vals) / len(vals), 5)
    return out


BASE_NOTE = """Why the overrides: 160×128 crops in fp32 because a 2-core CPU does ~1.5 s a step there (bf16
training needs the tiled conv3d workaround and was not faster); λ5 = 0 (the only VGG-16 here is HED's
edge-tuned one and it triples the step); λ4 = 0 from random init (with the paper's λ4 and depth scale
the network collapsed to a constant depth; even at the reduced scale the term slows the first
hundreds of steps); the rate halves every 4 epochs of ~170 samples instead of the paper's 2 epochs of
DTU (which would stop learning within the budget)."""


def ingredients_table(prov: dict) -> str:
    """Markdown: one row per run a soup averages (command, steps, wall time, overrides beyond TRAIN_SET)."""
    rows = ["| ingredient | command | steps | wall time | overrides |", "|---|---|---|---|---|"]
    for n, g in enumerate(prov.get("ingredients", []), 1):
        sets = " ".join(x for x in g.get("train_set", []) if x not in TRAIN_SET)
        minutes = g.get("elapsed_s", 0) / 60
        rows.append(f"| {n} | `{g.get('command', '?')}` | {g.get('step')} | {minutes:.1f} min | `{sets}` |")
    return "\n".join(rows)


def recipe_note(prov: dict) -> str:
    """Why the recipe looks as it does: the base recipe's reasons, or the fine-tuning run's start."""
    init = init_of(prov)
    if not init:
        return BASE_NOTE
    teacher = prov.get("teacher") or "none"
    total = sum(g.get("elapsed_s", 0) for g in lineage(prov)) / 60
    if prov.get("ingredients"):
        n, share = len(prov["ingredients"]), prov.get("start_share", 0.0)
        what = (f"The mean of the weights of {n} runs fine-tuned from `{Path(init).name}` (a model soup)"
                if not share else
                f"{share:g} × the weights of its start `{Path(init).name}` + {1 - share:g} × the mean of "
                f"{n} run{'s' if n > 1 else ''} fine-tuned from it (WiSE-FT, Wortsman et al. 2022)")
        return (f"{what}, each on the pseudo-labels of teacher `{Path(teacher).name}`:\n\n"
                f"{ingredients_table(prov)}\n\nLineage ({total:.0f} min of training in all):\n\n"
                f"{lineage_table(prov)}\n\n{BASE_NOTE}")
    return (f"Fine-tuned from `{Path(init).name}`, pseudo-labels of teacher `{Path(teacher).name}` on every "
            f"training scene (`--teacher`); the overrides of the base recipe apply (reasons below). "
            f"Lineage ({total:.0f} min of training in all):\n\n{lineage_table(prov)}\n\n{BASE_NOTE}")


def write_card(weights: Path, sections: list[Path] | None = None) -> Path:
    """MODEL_CARD.md beside the weights, from the checkpoint's provenance, then each markdown file of
    ``sections`` in order (the evaluation tables, the ablation); a missing file stops with one line."""
    import torch

    ckpt = torch.load(weights, map_location="cpu", weights_only=False)
    prov, mc = ckpt.get("provenance", {}), ckpt.get("model_conf", {})
    params = sum(v.numel() for v in ckpt["model"].values())
    last, of = prov.get("last_terms") or {}, ""
    if not last and prov.get("ingredients"):  # a soup trains nothing itself: its first run's terms
        last, of = prov["ingredients"][0].get("last_terms") or {}, " of the soup's first ingredient"
    terms = "\n".join(f"| {k} | {v} |" for k, v in last.items()
                      if "/" not in k and k != "total") or "| – | – |"
    text = f"""# patchrecon default checkpoint

Produced by `pipelines/pretrain.py` in this repository (never edited by hand); loaded by `run`,
`depth` and `selfsupervise` as `--weights default`.

| | |
|---|---|
| backbone | {mc.get("backbone")} (features {mc.get("feature_channels")}, hypotheses {mc.get("num_depths")}) |
| parameters | {params:,} ({weights.stat().st_size / 1e6:.1f} MB) |
| command | `{prov.get("command", "?")}` |
| training overrides | `{" ".join(prov.get("train_set", []))}` |
| steps | {prov.get("step")} |
| wall time | {prov.get("elapsed_s", 0) / 60:.1f} min |
| machine | {prov.get("machine", "?")} |
| data | {", ".join(prov.get("data", []))} |
| final total loss{of} (mean of last 50 steps) | {last.get("total")} |

Ground truth used in training: no depth maps, ever (photos, cameras, sparse points).

{recipe_note(prov)}

## Final loss terms{of} (mean of the last 50 logged steps, μ-weighted sums over stages)

| term | value |
|---|---|
{terms}

"""
    for md in sections or []:
        if not Path(md).is_file():
            raise PatchreconError(f"model card section {md} does not exist")
        text += Path(md).read_text().rstrip("\n") + "\n\n"
    card = weights.parent / "MODEL_CARD.md"
    card.write_text(text)
    return card


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=REPO / "runs" / "pretrain")
    p.add_argument("--minutes", type=float, default=60.0, help="training budget (resumes count it)")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--views", type=int, default=8, help="views per synthetic scene")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--real-max-size", type=int, nargs="+", default=[400], help="longest side of the real "
                   "scenes; several: each scene at every size (train.max_image_size must allow the largest)")
    p.add_argument("--no-real", action="store_true", help="synthetic scenes only")
    p.add_argument("--presets", nargs="*", default=list(TRAIN_PRESETS), help="synthetic presets to train on "
                   "(none: the real scenes only)")
    p.add_argument("--seeds", type=int, nargs="+", default=list(TRAIN_SEEDS), help="scene seeds of each "
                   "synthetic preset (more seeds: more training scenes; held-out evaluation seeds refused)")
    p.add_argument("--real-repeat", type=int, default=1, help="list each real scene this many times "
                   "(its views are that many samples of an epoch: real photos weighted up)")
    p.add_argument("--export-only", action="store_true")
    p.add_argument("--no-export", action="store_true")
    p.add_argument("--card", type=Path, nargs="+", default=None, metavar="MD",
                   help="write MODEL_CARD.md with these markdown sections (evaluation, ablation) after it")
    p.add_argument("--data", type=Path, default=None, help="training scenes folder (default OUT/data; "
                   "share one between runs of an ablation)")
    p.add_argument("--textures", type=Path, default=None, help="a folder of photos: add the "
                   "photo-textured synthetic presets (e.g. ../shared/data; read at training time only)")
    p.add_argument("--init", default="", help="start from these weights ('default', a path; empty: random)")
    p.add_argument("--teacher", default="", help="label the training scenes with this network and train "
                   "on its pseudo-labels too (teacher → student; 'default' or a checkpoint path)")
    p.add_argument("--finetune", action="store_true", help="the fine-tuning round's settings (FINETUNE) on "
                   "top of the recipe; with --init and --teacher")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="config override on top of the recipe (repeatable)")
    p.add_argument("--soup", type=Path, nargs="+", default=None, metavar="RUN",
                   help="OUT becomes the mean of these runs' weights (fine-tunes of one start), then "
                   "exported")
    p.add_argument("--start-share", type=float, default=0.0, help="with --soup: this share of the runs' "
                   "start weights in the mean (WiSE-FT; one run is then enough)")
    args = p.parse_args(argv)
    setup_logging(False)
    held_out = sorted(set(args.seeds) & set(HELD_OUT_SEEDS))
    if held_out:
        sys.exit(f"pretrain: seeds {held_out} are held-out evaluation seeds; train on others")
    command = " ".join([Path(sys.argv[0]).name, *(argv or sys.argv[1:])])
    if args.soup:
        try:
            soup(args.soup, args.out, command, args.start_share)
        except PatchreconError as e:
            sys.exit(f"pretrain: {e}")
    elif not args.export_only:
        from patchrecon.train import train

        t0 = time.time()
        root = args.data or args.out / "data"
        data = synthetic_scenes(root, args.views, args.width, args.height, args.textures, tuple(args.presets),
                                tuple(args.seeds))
        if not args.no_real:
            data += real_scenes(root, args.real_max_size) * max(args.real_repeat, 1)
        extra = (FINETUNE if args.finetune else []) + list(args.sets)
        if args.init:
            extra.append(f"train.init_weights={resolve_weights(args.init)}")
        if args.teacher:
            extra.append("train.pseudo_labels=true")
        conf = train_config(args.device, args.minutes, args.epochs, extra)
        labels = label_scenes(conf, data, resolve_weights(args.teacher)) if args.teacher else {}
        args.out.mkdir(parents=True, exist_ok=True)
        record = {"command": command,
                  "data": list(dict.fromkeys(p.name for p in data)), "real_repeat": args.real_repeat,
                  "machine": machine(args.device),
                  "train_set": TRAIN_SET + extra, "data_seconds": round(time.time() - t0, 1),
                  "teacher": args.teacher, "labels": labels, "config": to_dict(conf)}
        if args.init:  # the start's lineage, as it is now (an export may replace the file later)
            record["parent"] = provenance_of(Path(resolve_weights(args.init)))
        (args.out / "pretrain.json").write_text(json.dumps(record, indent=2))
        train(conf, data, args.out, resume=True)
    if not args.no_export:
        export(args.out)
    if args.card is not None or args.export_only:
        try:
            write_card(DEFAULT_OUT, args.card)
        except PatchreconError as e:
            sys.exit(f"pretrain: {e}")
    return 0


def resolve_weights(spec: str) -> str:
    """'default' → the shipped checkpoint's path (so the run's record names a file), else ``spec``."""
    from patchrecon.runtime import DEFAULT_WEIGHTS

    return str(DEFAULT_WEIGHTS) if spec == "default" else spec


def machine(device: str) -> str:
    import os

    import torch

    if device == "cuda" and torch.cuda.is_available():
        return f"{torch.cuda.get_device_name(0)} (CUDA), torch {torch.__version__}"
    cpu = platform.processor() or platform.machine()
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    return f"{cpu}, {os.cpu_count()} CPU cores, torch {torch.__version__}"


if __name__ == "__main__":
    from patchrecon.launch import ensure_allocator

    ensure_allocator()  # tcmalloc, else glibc with huge pages (patchrecon.launch): one re-exec
    sys.exit(main())
