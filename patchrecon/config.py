"""Configuration: one documented dataclass per stage, named presets, YAML dump/load.

Every run writes its resolved ``PipelineConfig`` to ``OUT/config.yaml`` so a result can be rerun.
Stage modules take their own section (``conf.sfm``, ``conf.fusion``...). Override from Python with
``replace_path(conf, "fusion.min_consistent_views", 3)``.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .errors import PatchreconError


@dataclass
class SfMConfig:
    max_image_size: int = 2000
    """Longest image side used for feature extraction and for the undistorted workspace images
    (fountain-P11, 3072 px: 2000 gives 0.05 % centre error in ~1 min; full size 0.04 % in 4x the time)."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model for SfM (PINHOLE, SIMPLE_RADIAL, OPENCV, ...)."""
    single_camera: bool = False
    """All photos share one camera (same body, same zoom)."""
    matcher: str = "auto"
    """'exhaustive', 'sequential', 'spatial' or 'auto' (exhaustive up to ``exhaustive_max_images``)."""
    exhaustive_max_images: int = 120
    """Largest set matched exhaustively when ``matcher='auto'``; beyond it, sequential."""
    mapper: str = "incremental"
    """'incremental' (COLMAP) or 'global' (GLOMAP-style, where pycolmap has it)."""
    num_threads: int = -1
    """Threads for pycolmap (-1: all cores)."""
    known_peak_threshold: float = 0.002
    """SIFT peak threshold on the known-camera path (denser features than the 0.0067 default)."""
    known_first_octave: int = -1
    """SIFT first octave on the known-camera path (-1 upsamples: more small-scale features)."""
    known_pair_selection: str = "frustum"
    """Known cameras: which photo pairs are matched. 'frustum': pairs whose view frusta overlap, from the
    poses alone (``known_max_pair_angle``, ``known_min_overlap``, ``known_max_pairs_per_image``; any set
    size); 'matcher': the pairs of ``matcher`` (exhaustive up to ``exhaustive_max_images``, then
    spatial or sequential; with 'epipolar' matching, which has no RANSAC to reject a pair, its
    wide-baseline pairs add wrong points)."""
    known_max_pair_angle: float = 75.0
    """'frustum': largest angle in degrees between the optical axes of a matched pair."""
    known_min_overlap: float = 0.1
    """'frustum': smallest mean share of each camera's frustum, sampled at 0.5–2× the scene depth,
    that the other camera sees."""
    known_max_pairs_per_image: int = 20
    """'frustum': each photo keeps its this many best-overlapping pairs (0: every pair that passes);
    a pair stays when either photo keeps it."""
    known_matching: str = "epipolar"
    """Known cameras: how a pair is matched. 'epipolar': SIFT descriptors compared only between
    keypoints within ``known_max_epipolar_error`` of each other's epipolar line (from the known poses)
    and in front of both cameras, then pycolmap's ratio test and cross check among those; no RANSAC.
    'pycolmap': pycolmap's matching and RANSAC verification, then its guided re-matching with the
    estimated geometry if ``known_guided_matching`` (the path before; its CPU guided matching compares
    every descriptor pair: 20–30× slower a pair with 8k features a photo, 4× with 2k)."""
    known_max_epipolar_error: float = 4.0
    """'epipolar': largest distance in pixels (at the photos' resolution) of a match from its epipolar
    line, in both photos (pycolmap's guided matching uses its 4 px RANSAC threshold)."""
    known_guided_matching: bool = True
    """'pycolmap' known-camera matching: guided re-matching after RANSAC."""
    first_octave: int = -1
    """SIFT first octave for SfM (-1: pycolmap's default, the image is upsampled once; 0: none)."""
    upsample_max_size: int = 1600
    """A first octave of -1 (upsampling) is used only for photos whose longest side, after
    ``max_image_size``, is at most this; larger photos start at octave 0 (4x cheaper, as accurate)."""
    max_num_features: int = 8192
    """SIFT features kept per image."""
    sequential_overlap: int = 10
    """Sequential matcher: each image is matched with this many following images."""
    seed: int = 0
    """Random seed of pycolmap's RANSAC and mapper (repeatable runs)."""


@dataclass
class ViewsConfig:
    num_sources: int = 10
    """Source views stored per reference (ranked, best first)."""
    theta0: float = 5.0
    """Co-visibility score: preferred triangulation angle in degrees (MVSNet/COLMAP)."""
    sigma1: float = 1.0
    """Co-visibility score: spread below theta0 (degrees)."""
    sigma2: float = 10.0
    """Co-visibility score: spread above theta0 (degrees)."""
    min_shared_points: int = 20
    """A reference sharing fewer points than this with its sources gets geometric-fallback sources."""
    min_points_for_range: int = 20
    """A view with fewer own sparse points takes its depth range from the scene bounds."""
    depth_percentiles: tuple[float, float] = (1.0, 99.0)
    """Robust percentiles of the camera-z of a view's sparse points."""
    depth_margin: float = 0.2
    """The range is widened by this share of its length on both sides (and clamped above 0)."""
    min_sources: int = 4
    """A reference needs this many sources sharing ≥ min_shared_points each, else it is ranked by the
    geometric fallback score; that fallback also fills every view up to this many sources."""
    mvsnet_depth_num: int = 192
    """DEPTH_NUM written into exported cam.txt files and assumed for 2-value MVSNet depth lines."""
    depth_stretch: float = 0.25
    """Relative widening: near end × (1 − s), far end × (1 + s) (COLMAP / colmap2mvsnet use 0.25);
    the wider of this and ``depth_margin`` applies."""
    range_from_sources: bool = True
    """Depth range also from the sources' sparse points that project into the view (weak texture:
    a view's own points cluster on its few textured spots)."""
    ground_near: bool = False
    """The near end of a view's range also reaches the ground it sees (the plane under the cameras
    through the lowest sparse points): outdoors the gravel or lawn in front of the camera has no SfM
    points, and a range from the points alone starts behind it. Off by default: on Sceaux (near end
    7.3 → 4.5) the fused cloud covered less of the photos' lower third (0.41 → 0.39, confidence
    filter off), the wider range coarsening the hypotheses; held-out synthetic abs-rel improved
    (weak 0.146 → 0.108) while F@2 moved by ±0.006. Rerun 2026-12-15 (confidence filter on, default
    fusion): 1.51M points covering 0.410 → 1.34M / 0.381; the ground's depth stays wrong (nearer than
    the facade's base, farther at the bottom rows): fronto-parallel sweeps do not find a surface
    seen at this grazing angle over the whole range — ``depth.ground_prior`` searches it per pixel."""
    max_depth_ratio: float = 10.0
    """``ground_near`` lowers the near end at most to far / this."""


@dataclass
class ModelConfig:
    backbone: str = "casmvsnet"
    """Registry name: 'casmvsnet' (default, PatchMVSNet-MS) or 'mvsnet'."""
    feature_channels: tuple[int, ...] = (32, 16, 8)
    """Feature channels per stage (coarse→fine); mvsnet uses the first."""
    num_depths: tuple[int, ...] = (48, 32, 8)
    """Depth hypotheses per stage (coarse→fine); mvsnet uses the first (paper MVSNet: 192)."""
    interval_ratios: tuple[float, ...] = (4.0, 2.0, 1.0)
    """Hypothesis spacing per stage in units of the base interval."""
    interval_scale: float = 1.06
    """CasMVSNet's interval scale multiplying the ratios."""
    reg_channels: int = 8
    """Base channel width of the 3D U-Net regularisers."""
    cost_chunk_mb: float = 1024.0
    """Memory (MiB) for one band of rows of a cost volume while it is built (1600×1200 needs bands)."""
    channels_last: bool = True
    """Channels-last 2D/3D layouts (what oneDNN's fast CPU convolutions want)."""
    compile_taps: bool = True
    """torch.compile the cost-volume sampling arithmetic on large CPU sweeps (3–4× faster on the
    AVX-512 machine; falls back); the depth stage uses it on large runs only
    (``depth.compile_min_pixels``)."""
    depth_spacing: str = "linear"
    """The first sweep's hypotheses evenly spaced in 'linear' depth, in 'inverse' depth (fine near,
    coarse far), or 'auto': inverse where depth_max ≥ ``inverse_depth_ratio`` × depth_min
    (``models/spacing.py``). Linear by default: held out (seeds 951, 8 presets, shipped weights)
    'auto' moved F@2 0.2953 → 0.2982 and abs-rel 0.061 → 0.054 (orbit ranges are 3–4.5× wide,
    facades < 3×), but on Sceaux — the wide outdoor range it is meant for — it lost points: one
    view switched, 1.51M → 1.46M points at the same lower-third coverage (0.410); with the ground
    in the ranges (``views.ground_near``, 4×) 1.34M / 0.381 → 0.85M / 0.265, the facade's dark
    windows drawn to the many near planes."""
    inverse_depth_ratio: float = 3.0
    """'auto' spacing sweeps in inverse depth from this far / near ratio of a view's range."""


@dataclass
class LossConfig:
    photometric: str = "patch"
    """'patch' (PatchMVSNet) or 'pixel' (baseline) photometric consistency."""
    patch_size: int = 3
    """m: side of the square patch of the patch-wise loss."""
    multiscale_merge: bool = True
    """Merge patches of neighbouring cascade stages (cascade only)."""
    w_photo: float = 0.8
    """λ1: photometric (patch or pixel) term."""
    w_ssim: float = 0.16
    """λ2: SSIM term."""
    w_geometric: float = 1.0
    """λ3: robust geometric consistency with the best source (0 switches it off)."""
    w_smooth: float = 0.01
    """λ4: edge-aware first+second-order depth smoothness."""
    w_feature: float = 1.0
    """λ5: VGG-16 feature alignment (switched off with a warning when no weights are found)."""
    stage_weights: tuple[float, ...] = (0.5, 1.0, 2.0)
    """μ_k per cascade stage (coarse→fine)."""
    image_norm: str = "unit"
    """Images the losses compare: 'unit' ([0, 1]) or 'standardize' ((x − mean) / std per image)."""
    best_k: int = 0
    """Per-pixel robust selection of the k best sources for the photometric term (0: mean of all)."""
    vgg_weights: str = ""
    """Path of a torchvision-format vgg16 state dict; empty: env PATCHRECON_VGG16, hub cache, HED."""
    smooth_depth_scale: float = 2.0
    """Smoothness sees depth · this / (depth_max − depth_min), the same in any scene unit (0: raw depth).
    Measured here (160×128 crops, 4 synthetic scenes, held-out rich scene, share within 1 % after 200
    steps from random init): 510 (DTU's range in mm, the paper's units) collapses the network to a
    constant depth (0.02); 20 → 0.06 at step 100; 2 → 0.39; no smoothness → 0.43. At 2 the term
    decides only where the photometric gradient is flat (weak texture)."""
    smooth_norm: str = "range"
    """How smoothness normalises depth: 'range' (depth · ``smooth_depth_scale`` / (depth_max − depth_min))
    or 'mean' (depth / its per-sample mean, as monocular self-supervision does: the same in any unit
    and at any distance, ``smooth_depth_scale`` unused)."""
    w_pseudo: float = 1.0
    """λ6: robust regression on pseudo-labels (fusion-confirmed depths and SfM points, ``losses/pseudo.py``)
    for samples that carry them (``selfsup.pseudo_rounds`` > 0); 0 switches it off."""
    pseudo_beta: float = 0.01
    """Pseudo-label term: log-depth residual where smooth-L1 turns from quadratic to linear (0.01 ≈ 1 %)."""
    pseudo_target: str = "depth"
    """What the pseudo-label term supervises: 'depth' (the robust log-depth regression of each
    stage's depth), 'volume' (cross-entropy of each stage's probability volume against the labels'
    two-hot targets, ``losses/pseudo.py``) or 'both' (their sum). Measured (stop 32, the round of
    ``selfsup.pseudo_rounds`` 1 on seed 931, 8 presets, 40 steps of 160×128 crops, fp32 AVX2), within
    1 % / weak / F@2: photometric adaptation alone 0.6321 / 0.4734 / 0.5417; 'volume' 0.6241 / 0.4507
    / 0.4996; 'volume' with ``w_pseudo`` 0.1 0.6244 / 0.4505 / 0.5017. Both lose on the weak preset,
    where the validation keeps them (its check 42.6 → 45.0 / 46.0 % confirmed) while the depth falls
    (0.738 → 0.676 / 0.683, F@2 0.683 → 0.378 / 0.393): the network's maps grow consistent and wrong
    (raw within 1 % per view 0.13–0.24 → 0.08–0.19) and the refit takes 45 % of the pixels (15 %)."""


@dataclass
class TrainConfig:
    epochs: int = 6
    """Passes over the training samples (paper: 6)."""
    lr: float = 1e-3
    """Adam learning rate (paper: 1e-3)."""
    lr_halve_every: int = 2
    """Halve the learning rate every this many epochs (paper: 2)."""
    batch_size: int = 1
    """Samples per step (paper: 2 on GPUs)."""
    num_sources: int = 4
    """Source views per training sample (paper: 4)."""
    height: int = 256
    """Training crop height (multiple of 32)."""
    width: int = 320
    """Training crop width (multiple of 32)."""
    max_image_size: int = 640
    """Images are resized so their longest side is at most this before cropping."""
    max_steps: int = 0
    """Stop after this many steps (0: no limit)."""
    max_minutes: float = 0.0
    """Stop after this many minutes (0: no limit)."""
    seed: int = 0
    device: str = "cpu"
    """'cpu' or 'cuda'."""
    bf16: bool = False
    """bf16 autocast for training (CUDA, or CPUs with AMX/AVX-512-bf16). Off by default. On the CPU the
    3D weight gradients are computed in float32 (torch 2.13's oneDNN bf16 kernel aborts, segfaults
    or returns NaN on wide inputs, see models/cpu_conv.py), so bf16 training runs: 640×512, 1 thread,
    loaded 2-core machine: 55 vs 64 s/step (0.86×), peak RSS 12.6 vs 15.0 GB; 160×128: 3.05 vs 2.92
    s/step (pipelines/bench_train_step.py)."""
    num_threads: int = 0
    """torch threads (0: torch's default)."""
    checkpoint_every: int = 200
    """Write a checkpoint every this many steps (and at the end)."""
    num_workers: int = 0
    """DataLoader worker processes (0: load in the main process; samples stay deterministic either way)."""
    cam_format: str = "auto"
    """How MVSNet cam.txt depth lines read: 'auto' (detected), 'mvsnet' (MIN INTERVAL) or 'patchmatchnet'."""
    init_weights: str = ""
    """Start from this checkpoint's weights (fine-tuning, curricula); empty: random init."""
    freeze: tuple[str, ...] = ()
    """Parameter-name prefixes kept fixed (e.g. ``features``: fine-tune the cost regularisers only, the
    photo features stay as trained)."""
    pseudo_labels: bool = False
    """Train on the pseudo-labels found in each training workspace (``WS/pseudo/``, written by a teacher
    network with ``patchrecon.pseudo``; the term is ``loss.w_pseudo``): teacher → student pretraining."""


@dataclass
class SelfSupConfig:
    weights: str = "default"
    """Start point: 'default' (shipped checkpoint), 'none' (random init) or a checkpoint path."""
    steps: int = 150
    """Adaptation steps on the scene's own views (in `run` with ``auto_size``: sized to the scene
    unless set to another value)."""
    max_minutes: float = 12.0
    """Time budget; adaptation stops at whichever of steps / minutes comes first. The minutes start at
    the first step (the start weights' validation and the loss before are not in them). In `run` with
    ``auto_size``: ``budget_share`` of the estimated depth + fusion time less the estimated checks and
    labelling passes, unless set (then the checks and passes come out of the minutes given)."""
    lr: float = 2e-4
    """Adam learning rate for adaptation."""
    height: int = 256
    """Adaptation crop height (multiple of 32)."""
    width: int = 320
    """Adaptation crop width (multiple of 32)."""
    max_image_size: int = 640
    """Images are resized so their longest side is at most this before cropping."""
    eval_views: int = 4
    """Views (evenly spread, centred crops) whose mean loss is reported before and after adapting."""
    checkpoint_every: int = 25
    """Steps between progress checkpoints, so an interrupted adaptation continues where it stopped."""
    objective: str = "checkpoint"
    """The loss adaptation minimises: 'checkpoint' (the ``loss`` section the start checkpoint was trained
    with, recorded in it; the ``loss`` fields set away from their defaults, e.g. by --set, are kept) or
    'config' (``loss`` as configured). A random start, or a checkpoint without a recorded objective,
    uses ``loss`` as configured either way. The shipped checkpoint was trained without the VGG term
    and with λ4 0.1 on depth / mean; held-out seed 931 (8 presets, 8 views 320×240, 40 steps of
    128×160, no pseudo-labels, no validation), depth within 1 % / F@2: no adaptation 0.5945 / 0.4933,
    'config' (VGG on, the paper's λ4 0.01 on the depth range) 0.5883 / 0.4873, 'checkpoint' 0.5987 /
    0.5036 (with lr 5e-5 instead of 2e-4: 0.5982 / 0.5011)."""
    pseudo_rounds: int = 1
    """Pseudo-label self-training rounds (0: photometric objective only). Round 1: the start network's
    depth → pseudo-labels (``patchrecon.pseudo``) → adaptation with ``loss.w_pseudo``; round r + 1
    recomputes the labels with round r's network. The ``steps`` are split evenly over the rounds.
    Each round adds one labelling pass (with ``pseudo_complete`` a completed depth pass of every view
    at ``max_image_size``); in `run` the rounds are dropped when that pass does not fit the budget
    (``selfsup_sizing.plan_for``). On since stop 42, measured with generation 3 and stop 40's planes
    rule (held-out 8 presets, 8 views 320×240, 40 steps, validated; the model card): one round over
    the photometric adaptation, depth within 1 % / F@2, training seeds 0 / 1: selection seed 931
    +0.0046 ± 0.0053 / +0.0059 ± 0.0051 and +0.0023 / −0.0004 (5 of 8 scenes each; training-seed
    noise 0.0012–0.0025 / 0.0032; over no adaptation +0.0079 / +0.0067, the photometric steps
    +0.0033 / +0.0008), report seed 991 +0.0064 ± 0.0023 / +0.0045 ± 0.0019 and +0.0030 / +0.0057.
    It loses on 931's weak preset (0.768 / 0.755 → 0.744 / 0.736, no adaptation 0.737).
    On the real scenes, `selfsupervise` of 40 steps then depth, SfM points within 1 % (the round
    also trains on them): templeSR 0.9441 → 0.9482, dinoSR 0.9410 → 0.9435 (no adaptation 0.9405 /
    0.9114), for ~20 % more adaptation time (the labelling pass: 72 / 95 s at one thread).
    Off until then: with generation 2 and the planes pass before stop 40's rule it gained within
    1 % / F@2 over the photometric adaptation on seed 931 +0.0008 / −0.0033 (``loss.pseudo_beta``
    0.003, ``lr`` 1e-4, ``loss.w_pseudo`` 0.3, no labels on blank regions, ``train.freeze``
    [features], ``pseudo_teacher``: no better) and on seed 991 +0.0042 / −0.0047."""
    pseudo_teacher: str = "start"
    """Whose depth round 1 labels: 'start' (the start network) or 'adapted' (a photometric round first:
    the ``steps`` are split over 1 + ``pseudo_rounds`` rounds, round 1 adapts without labels and its
    student labels round 2). With validation, every round ends with a check (a discarded first round
    ends the adaptation). Measured as 80 steps (40 photometric + 40 labelled, checks at 40 and 80)
    against the photometric 40, held-out 8 presets, depth within 1 % / weak / F@2: seed 931 (chose)
    +0.0046 / +0.0112 / +0.0060 (2 presets changed: the round was kept on lighting and facade_weak),
    while 80 photometric steps with the same checks gave −0.0007 / 0 / −0.0018; seed 991 −0.0005 /
    −0.0016 / −0.0005 (kept on 2 presets), training seed 1 ±0 (kept on none): no gain on the report
    seed, so 'start' stays."""
    update: str = "weights"
    """What a step changes: 'weights' (Adam on the objective) or 'statistics' (the forward pass alone, in
    training mode: only the batch norms' running statistics move to the scene, as AdaBN, Li et al. 2016;
    about a third of a step's time)."""
    wise_share: float = 0.0
    """At the end of each round, before its check, the weights become this share of the start weights
    plus the rest of the round's (WiSE-FT, Wortsman et al. 2022, as the shipped checkpoint's rounds
    are: ``pretrain.py --start-share``); 0 keeps the round's weights as trained. Measured (stop 34,
    generation 3, selection seed 931, 8 presets, 40 steps of 160×128 crops, validated, fp32 AVX2):
    one pseudo-label round with 0.5 against the photometric adaptation, within 1 % / weak / F@2
    0.6355 / 0.4758 / 0.5374 against 0.6357 / 0.4782 / 0.5392 (−0.0001 ± 0.0033, 3/8; facade_weak
    +0.013, hard −0.020): no gain on the seed it would be chosen on, so off and not run on the
    report seed."""
    pseudo_min_views: int = 3
    """N2 of the fusion test that confirms a pixel as a pseudo-label (0: fusion's per-pixel rule,
    ``fusion.rule``); the other thresholds are ``fusion``'s but for ``pseudo_max_depth_error``.
    Measured with the default network, rich synthetic scenes of 6–8 views at 160×128 (fp32 labels):
    N2 3 at 0.5 % error labels 0.29–0.36 of the GT pixels, 0.91–0.92 of them within 1 % of GT; at
    0.3 %, 0.20–0.28 and 0.93–0.95; N2 4 at 0.5 %, 0.15–0.25 and 0.94–0.96. Weak-texture scenes (8
    views, 320×240, bf16): N2 2 at 1 % 0.55 within 1 %, N2 3 at 0.3 % 0.79 (the network's errors on
    blank surfaces agree across views)."""
    pseudo_max_depth_error: float = 0.003
    """Relative depth difference a source may have from a pixel that becomes a label (fusion's
    ``max_depth_error`` for the labels; 0: fusion's own)."""
    pseudo_sfm: bool = True
    """Also use the SfM track points of ``sparse/`` as pseudo-labels (in the views of their track)."""
    pseudo_complete: bool = True
    """Label from the depth stage's finished maps: the labelling network's maps go through the planes
    pass and the photometric refinement (``depth.planes``, ``depth.refine``) before fusion's verdict,
    so the student learns the completed, refined depths rather than its teacher's raw ones."""
    auto_size: bool = True
    """In `run` (not the `selfsupervise` command): size the adaptation to the scene
    (``selfsup_sizing``: crop from the image size, steps from the view count, time ≤ ``budget_share``
    of the estimated depth + fusion time, from one timed depth inference), validate it (``validate``)
    and skip it when ``min_steps`` do not fit. Only fields left at their defaults are sized: an
    explicit ``steps`` or ``max_minutes`` (or ``height``/``width``) is kept as given."""
    budget_share: float = 1 / 3
    """With ``auto_size``: adaptation time ≤ this share of the estimated rest of `run` (depth + fusion)."""
    min_steps: int = 40
    """With ``auto_size``: fewer steps fit in the budget → no adaptation (one line says so; summary.json
    records why). The measured gains (model card, held-out 8-view scenes) took 40 steps. Fewer did not
    pay (stop 39, 20 until then): three held-out synthetic scenes of 30 views 640×480 (seeds 996, 997),
    each a default `run` given the budget's 15–19 steps of 160×128 against the same workspace without
    adaptation, F@2 / depth within 1 %: rich 0.9084 → 0.9129 / 0.8143 → 0.8124 (kept), facade_weak
    0.6240 → 0.6213 / 0.5934 → 0.5941 (kept), hard discarded by its check (38.2 → 12.2 % of the pixels
    confirmed): no gain, for 68–71 s against 118–180 s of depth + fusion."""
    validate: bool = True
    """Every ``val_every`` steps (by default once, after the last step), the share of the pixels of
    ``val_views`` views that ``val_min_views`` sources confirm after the depth stage
    (``selfsup_validation``); stop after ``val_patience`` checks without gain and keep the best
    weights; no gain at the first check → the start weights are kept (``discarded`` says why).
    Local runs only."""
    val_every: int = 0
    """Steps between validations, counted from each round's start (0: one check per round, after its last
    step: keep the adaptation or not)."""
    val_views: int = 1
    """Validation views (evenly spread) whose confirmed share is measured, each with 3 sources (a check
    is a completed depth pass of these and their sources). One view was enough: held-out seed 991, the
    same adaptations, the check at 320 px of one view kept 4 scenes whose depth within 1 % changed by
    +0.096, +0.022, +0.008, −0.001 and discarded the 4 that lost 0.002–0.011."""
    val_image_size: int = 0
    """Longest side of the validation depth maps (0: the depth stage's, ``depth.max_image_size``).
    Smaller maps do not judge the depth the run delivers: held-out seed 931, 8 presets, a 40-step
    adaptation with a pseudo-label round, the completed validation at 160 px rose on all 8 scenes (+0.006
    … +0.023) where the GT share within 1 % fell on 5; at the depth's 320 px it rose on the 3 scenes
    whose depth gained most (+0.001 … +0.082) and by < 0.005 or fell on the others."""
    val_complete: bool = True
    """Validate the depth the depth stage delivers: the validation maps go through its planes pass and
    refinement (``depth.planes``, ``depth.refine``) before fusion's test. The network's raw maps do not
    predict it (seed 931 as above, 160 px: the check fell on the scene whose depth gained +0.082 and
    rose by +0.068 on one that lost 0.004)."""
    val_min_views: int = 2
    """Agreeing sources (N2, fusion's ``fixed`` rule) that confirm a validation pixel."""
    val_patience: int = 2
    """Checks without gain before stopping."""
    val_sfm_guard: bool = False
    """A check counts as a gain only if the validation maps also meet the scene's SfM points no worse
    than the start weights' (share of their observations within 1 % of the depth, at most
    ``selfsup_validation.SFM_TOLERANCE`` lower). The points are triangulated from feature matches,
    independently of the network, so an adaptation that makes the maps agree with each other but
    not with the scene (pseudo-labels learned where they are loose) is not kept. Selected on seed 931
    (8 presets, 40 steps, fp32 AVX2; SfM agreement of all views' final maps against the GT change of
    depth within 1 %): the same sign on all 9 adaptations looked at (sup on rich, lighting, specular,
    noisy, facade_weak, hard: +0.0017, −0.0075, −0.0048, +0.0030, +0.018, +0.0097 against +0.0006,
    −0.0098, −0.0060, +0.0022, +0.0142, +0.0053; the pseudo-label round on weak −0.0044, where its
    F@2 fell 0.054 and its check rose, and hard +0.024; the volume target on weak −0.074). On the
    report seed 991 it changed no decision of the photometric adaptation and one of the pseudo-label
    round (hard: its check rose 5.33 → 6.99 %, its SfM agreement fell 20.26 → 19.99 %): the round
    with the guard 0.6225 / 0.4582 / 0.5208 within 1 % / weak / F@2, the photometric one 0.6240 /
    0.4657 / 0.5233, no adaptation 0.6206 / 0.4543 / 0.5196. Off until a seed it was not chosen on
    shows a gain."""


@dataclass
class RefineConfig:
    """Photometric refinement of the depth around the network's (``patchrecon.refine``), in the depth
    stage's last pass, PatchMatch-like: ``rounds`` rounds of propagation (each pixel tries its
    neighbours' depths ``propagate`` pixels away) and search (depths d·(1 + k·step), |k| ≤ ``steps``,
    the best refined by a parabola), every depth scored by the NCC of a ``window``² patch with the
    best sources, where the photo has texture and matches.

    Measured with the shipped weights after the planes pass (off → these defaults): held-out
    synthetic seed 973 (8 views 320×240, never used for a choice) F@2 0.324 → 0.465 over the 8
    presets (rich 0.444 → 0.680, facade 0.367 → 0.578, specular 0.431 → 0.665, noisy 0.423 → 0.597,
    lighting 0.402 → 0.601, hard 0.138 → 0.154, facade_weak 0.145 → 0.191, weak 0.245 → 0.253),
    depth within 1 % 0.552 → 0.572, but weak pixels within 1 % 0.317 → 0.303; the SfM points within
    1 % of the depth on templeSR 0.768 → 0.931 and dinoSR 0.784 → 0.903 (the settings were chosen
    there: the search alone, ±2 %, gave 0.81 / 0.75; propagation from 4 and 12 px in 6 rounds of
    ±0.5 % made the difference), their clouds 232k → 294k points, 0.948 → 0.974 inside the
    silhouettes, and 461k → 578k, 0.963 → 0.973."""

    enabled: bool = True
    """Run the refinement (``--set depth.refine.enabled=false`` leaves the depth as it is)."""
    steps: int = 2
    """Depths tried on each side of the current one. A best at either end is not taken, so a round
    moves a depth by less than steps · step (taking it: dinoSR 0.903 → 0.887 of its SfM points
    within 1 %; 4 steps in 4 rounds, with min_gain 0.05: templeSR 0.900, dinoSR 0.880 against 0.898
    / 0.895 with 2)."""
    step: float = 0.0025
    """Relative depth step (2 steps: ±0.5 % a round)."""
    window: int = 7
    """Patch side (pixels) of the NCC."""
    sources: int = 3
    """Best sources scored (the mean of the two best of them decides)."""
    min_variance: float = 4.0
    """Pixels whose patch variance (grey levels²) is below this keep their depth (no texture)."""
    max_cost: float = 0.9
    """Pixels whose best 1 − NCC is above this keep their depth."""
    min_gain: float = 0.0
    """Pixels whose best cost is not this much below the cost at their current depth keep it (0.05:
    templeSR 0.931 → 0.910, dinoSR 0.903 → 0.898 of the SfM points within 1 %)."""
    propagate: tuple[int, ...] = (4, 12)
    """Before the search, every pixel tries the depths of its neighbours this many pixels away
    (left, right, up, down; on a map ``propagate_width`` wide, more on a wider one) and keeps the
    best that lowers its cost (empty: none)."""
    propagate_width: int = 640
    """The ``propagate`` offsets are for maps this wide (where they were chosen: templeSR, dinoSR):
    a wider map's scale with its width, so they reach as far across the surface (0: the same pixels
    at every size). Maps up to this wide are unchanged; a 2000 px map tries 12 and 38 px. A large
    map gets one round (``budget``), so the offsets are all the reach it has. Measured on the same
    network maps, the planes pass and fusion rerun (0 → 640): Sceaux (11 views of 2000×1471, the
    peer's SfM model) 3.338M → 3.367M points, its depths within 1 % of the peer's (OpenMVS) nearest
    point 0.774 → 0.791 over all views' pixels that have one (their lower third 0.639 → 0.687), the
    600k-point subsample covering 0.447 → 0.446 of the photos' lower third (the same number of cost
    evaluations: no extra time); photo 100_7103 held out (``eval_heldout``) 22.72 → 22.94 dB on the
    pixels its cloud covers, covering 0.374 → 0.378 of it; held-out synthetic at 1280×960 (8 views),
    F@2 seed 1013 (8 presets) 0.6701 → 0.6726 (6 higher), seed 1014 (6 presets, not weak and hard)
    0.7256 → 0.7299 (6 higher), depth within 1 % 0.6940 → 0.6944 and 0.7693 → 0.7689. More rounds
    instead (``budget`` 6: 4 rounds at 1280×960, 2 on Sceaux) raised Sceaux's agreement with the
    peer to 0.798 but cost seed 1013 F@2 0.6701 → 0.6652 and within 1 % 0.6940 → 0.6858."""
    rounds: int = 6
    """Propagation and search, this many times."""
    confidence: bool = False
    """The confidence of a textured pixel becomes the network's × (1 − its final cost / 2). Held
    out, seed 973: AUC of confidence against |error| < 1 % 0.678 → 0.782 over the 8 presets (0.743
    before the planes pass; only hard fell, 0.709 → 0.654), depths within 1 % among those above
    fusion's threshold 0.579 → 0.601, F@2 unchanged (0.4648 / 0.4647); templeSR and dinoSR clouds
    within 1 % of their points and 0.0002 of their inside share. Off by default: on Sceaux (fresh
    default run) it cut the lower third's coverage 0.522 → 0.498 — the grazing gravel and lawn
    match at a low NCC and fall under fusion's threshold."""
    budget: float = 2.0
    """Megapixel-rounds per view: a map of P megapixels gets min(rounds, ⌊budget / P⌋) rounds, at
    least one (0: always ``rounds``)."""


@dataclass
class PlanesConfig:
    """Planar completion and sky removal, the depth stage's last pass (``patchrecon.planes``).

    Weakly textured surfaces (a white floor, a wall, plaster) give the network no photometric
    signal: its depth there is a mottled guess and fusion keeps little of it. Per view the pass
    splits the photo into edge-free regions, fits a plane (inverse depth affine in the pixel
    coordinates) to the pixels of each region that fusion's rule confirms on the network's maps,
    and gives the region's unconfirmed pixels the plane's depth; a region whose photo matches its
    best sources better at infinity (rotation only) than at its depth is sky: no depth there.

    Measured (shipped weights, pass off → on): held-out synthetic seed 973 (8 presets, never used to
    choose anything) depth within 1 % 0.482 → 0.552, weak pixels 0.169 → 0.317, F@2 0.301 → 0.324
    (7 presets up, noisy −0.003); seed 951: F@2 0.299 → 0.319, all 8 up; the demo (its thresholds
    were chosen there) within 1 % 0.225 → 0.517, F@2 0.217 → 0.506; dinoSR 336k → 454k points, inside
    its silhouettes 0.954 → 0.963; templeSR unchanged (no region is large and bright enough); Sceaux
    1.53M → 1.63M points, lower-third coverage 0.507 → 0.515 (78 s for 11 views of 2000 px)."""

    enabled: bool = True
    """Run the pass (the network's own maps stay in ``depth/network/``)."""
    edge_low: float = 8.0
    """Canny's low threshold (grey levels, on the photo blurred with sigma 1 px)."""
    edge_high: float = 24.0
    """Canny's high threshold."""
    min_region: float = 0.002
    """Smallest region considered, as a share of the view's pixels."""
    min_brightness: float = 48.0
    """Regions whose median brightest channel is below this (grey levels) are left alone: templeSR's
    dim black cloth (18–47) took planes and 0.95 → 0.94 of the temple's points stayed inside its
    silhouettes."""
    min_support: int = 50
    """Confirmed pixels a region needs for a plane."""
    support_reach: int = 0
    """In a blank region (``blank_std``) only the confirmed pixels on its edge band and at most this
    many px inside it support its plane (-1: all of them; 0: the band alone, the edge pixels outside
    the region), and the plane replaces the confirmed depths deeper inside that are off it (by more
    than ``deep_tolerance``). 0 since stop 28: with the bf16 poses fixed, the network's depth on the
    blank pixels just inside a region's edge is farther than the truth (the demo's floor, 0–3 px
    inside: +0.24–0.26 %, against +0.14 % on its edge pixels), and the planes resting on them were
    0.1–0.5 % too far, more than F@2's 2 mm (0.28 %) allows. Chosen on seed 931 (the pass rerun on
    the shipped network's maps, reach 2 → 1 → 0): weak F@2 0.530 → 0.593 → 0.648 (within 1 % 0.692
    → 0.697 → 0.689), facade_weak F@2 0.202 → 0.292 → 0.300 (0.562 → 0.565 → 0.566); the other six
    presets have no blank region. Checked on seed 991 (2 → 0): weak F@2 0.576 → 0.602 (within 1 %
    0.682 → 0.683), facade_weak 0.218 → 0.241 (0.534 → 0.539); the demo F@2 0.751 → 0.824, within
    1 % 0.769 → 0.759, weak pixels 0.762 → 0.751. Before, 2 was chosen on seed 951 with the former
    network and no vote, where fusion confirms the network's consistent guesses on a blank surface
    too: on seed 951 (12 views 480×360, shipped network) the
    edge band's confirmed depths were 0.75–1.0 within 1 %, those more than 6 px inside 0.03–0.4, and
    RANSAC over all of them took the guesses' plane (weak's floor: 30 % of its support on the true
    plane, 32 % on the guesses'). Chosen there on the fill alone (within 1 %, weak 0.452 → 0.610 /
    0.644 / 0.642 at reach 1 / 2 / 3, + replacing the deep guesses 0.665; facade_weak 0.478 → 0.543).
    The whole depth stage, fused at the defaults, F@2 (``pipelines/fusion_study.py``, old → new):
    seed 951 weak 0.380 → 0.678, facade_weak 0.265 → 0.369; held-out seed 973 weak 0.292 → 0.441,
    facade_weak 0.266 → 0.410 (depth within 1 %: 0.259 → 0.397, 0.551 → 0.632), the other seven
    presets within ±0.01 (each region now draws from its own generator, which alone moved hard by
    +0.001 / +0.010). Real scenes, where no region below the top row is blank: dinoSR SfM agreement
    0.929 → 0.926, 605k → 606k points; templeSR 0.942, 312k; Sceaux lower third 0.528 → 0.527 (the
    same 0.527 with the blank test off: the draws). Without the blank test (every region; measured
    with the earlier shared draws) dinoSR fell to 0.919–0.924, where the test with those same draws
    reproduced 0.929 exactly; Sceaux's ground fell to 0.514–0.516, but the test with those draws gave
    0.519 there too, so on Sceaux the difference is mostly the draws."""
    blank_std: float = 0.55
    """A region is blank when the median local spread of its photo (standard deviation over 5×5 px,
    grey levels, after the 1-px blur) is below this (0: none is). Measured per region: the synthetic
    blank surfaces 0.2 (weak, facade_weak), hard's 0.46–0.51 (noise, exposure changes; its box faces
    up to 0.57); Sceaux's sky 0.49–0.57, its gravel and facade 0.6–1.1, dinoSR's plaster 1.0–2.8, the
    textured presets 0.7–3. On real photos, sensor noise keeps most surfaces above it: there the
    network sees something and its confirmed depths inside a region are kept as support.

    0.35 → 0.55 (stop 43): hard's walls, box faces and shadowed floor patches become blank, so their
    planes rest on the edge band alone, and the network's consistent guesses inside them (0.04–0.39
    within 1 % of GT on seed 931, against 0.5–0.7 on the band) no longer hold them. The pass rerun
    on the shipped network's maps, hard's within 1 % / F@2: selection seed 931 0.207 / 0.173 → 0.245
    / 0.272; report seeds 991–994 0.175 / 0.142 → 0.178 / 0.171, 0.202 / 0.166 → 0.219 / 0.231, 0.215
    / 0.201 → 0.258 / 0.206, 0.201 / 0.205 → 0.202 / 0.246; seed 998 at 30 views 640×480 0.367 /
    0.601 → 0.513 / 0.747. facade_weak: 931 0.5944 / 0.3370 → 0.5957 / 0.3380; 991–993 F@2 0.2671 →
    0.2719, 0.3143 → 0.3150, 0.3298 → 0.3275. The other six presets of 931, and weak, lighting and
    noisy of 991, are the same bit for bit (no region between the two levels); so are the clouds of
    templeSR, dinoSR and Sceaux (Sceaux's sky regions turn blank, but reach the top row: no plane).
    The big floor of hard stays wrong (931, view 3: its plane 19 % near): only 2 % of its edge band's
    confirmed pixels lie on the floor, the rest on the surfaces around it (its own edges are mostly
    cast shadows, which the moving light moves: likely why so few are confirmed, not measured edge by
    edge). At 30 views 640×480 (seed 998) a few of weak's and lighting's regions lie between the two
    levels: within 1 % 0.7088 → 0.7092 and 0.7509 → 0.7521. Earlier (an older
    network, before the band's check and the vote's fixes) 0.55 had cost hard 0.193 → 0.178 on seed
    991."""
    tolerance: float = 0.015
    """Relative depth error of a plane's inliers."""
    deep_tolerance: float = 0.003
    """In a blank region, a confirmed depth deeper inside than ``support_reach`` that is off its plane
    by more than this (relative) takes the plane's depth. Adapted networks guess blank surfaces close
    to their plane, within the inlier ``tolerance`` but coarser than the plane. Chosen on seed 931
    (rerunning the pass on the same network maps, 1.5 % → 0.5 % → 0.3 %): weak within 1 % 0.544 →
    0.555 → 0.556, F@2 0.519 → 0.533 → 0.535; facade_weak 0.531 → 0.541 → 0.542, F@2 0.184 → 0.189 →
    0.190; with the pseudo-label adaptation weak F@2 0.573 → 0.586 (hard and the textured presets
    have no blank region: unchanged). Seed 991, 1.5 % → 0.3 %: weak 0.598 → 0.609, F@2 0.583 → 0.592;
    facade_weak 0.486 → 0.495, F@2 0.196 → 0.199; adapted weak F@2 0.559 → 0.569."""
    min_inliers: float = 0.25
    """Share of a region's confirmed pixels the plane must explain."""
    min_spread: float = 0.3
    """The inliers' spread (standard deviation along their minor axis) relative to the region's: a
    plane is not extrapolated from one corner or one edge of its region. It lets through a band that
    holds one edge and an occluder's pixels: on hard (seed 1015, 1280×960) the blank wall's and
    floor's planes come out 18–26 % near, F@2 0.084. Tried (stop 46), not kept: a plane also had to lie
    within 10 % of the network's median depth over its region. 1280×960, seed 1015: hard 0.084 → 0.148
    (precision 0.09 → 0.48), the 7 other presets −0.0014 … +0.0052 (mean F@2 +0.0091); 320×240 (8
    presets) seeds 931 / 1016 / 1017: −0.0024 / +0.0076 / −0.0027 (hard −0.024 / +0.022 / −0.026);
    Sceaux's lower-third coverage 0.446 → 0.441."""
    skip_top: bool = True
    """Regions that reach the photo's top row get no plane: outdoors that is the sky, to which the
    network gives far depths consistent enough across views for fusion to confirm a plane (Sceaux's
    blue sky took one). Measured again with the edge-band support on every region (seed 951): off,
    facade_weak's F@2 0.351 → 0.324 (its wall and sky are one region and the wall's plane covers the
    sky), facade 0.777 → 0.764. Again in stop 29 (seed 931, the shipped network's maps): off, the
    merged wall gets its plane (facade_weak within 1 % 0.566 → 0.670) but the cloud is worse (F@2
    0.300 → 0.270, F@5 0.626 → 0.572: the wall's plane is 0.1–0.6 % near, a quarter of it within 0.3 %,
    and it covers the sky), and the backdrops of the other presets take planes (F@2 −0.005 …
    −0.012); with a per-pixel sky test (9×9-px grey differences at infinity against the plane, as
    ``sky_ratio`` / ``sky_margin``) keeping the plane off the sky, facade_weak F@2 0.282, rich 0.682
    (0.690 on). Stop 44 gave a blank region that reaches the top row its plane inside the convex hull
    of the plane's confirmed pixels, where that hull held 0.6 of it. facade_weak's wall and sky hold
    0.59–0.87; Sceaux's skies lie above their skylines and hold 0.17–0.53. On held-out facade_weak,
    8 views (995–1002), depth within 1 % went 0.562 → 0.650 and F@2 0.317 → 0.327. At 30 views
    640×480 (998) F@2 fell 0.6229 → 0.5701: the region is wall, ground and sky in one, and one plane
    does not fit it. With the fill kept to the pixels whose depth lay within 2 % of the plane, that
    scene gave 0.6233. On fresh seeds 1003–1010, within 1 % rose +0.0096 ± 0.0036 (7 of 8) and F@2
    +0.0018 ± 0.0036, within its error (1007: −0.021); 1003 at 30 views 640×480 gave 0.5917 → 0.5938.
    Not kept: the region needs a plane for each of its surfaces."""
    band_std: float = 0.6
    """The regions that are not blank but whose spread (``blank_std``'s measure) is below this take
    their plane by ``textured_support``; the others from all their confirmed pixels. 0.6: above
    hard's surfaces (0.5: noise, exposure changes; blank since ``blank_std`` 0.55, so this band now
    holds only the regions between 0.55 and 0.6), below Sceaux's gravel and facade (0.6–1.1), dinoSR's
    plaster (1.0–2.8) and the textured presets (0.7–3), whose confirmed pixels inside hold their planes
    better than their edge bands (dinoSR with every textured region on the edge band's plane first: SfM
    agreement 0.9114 → 0.9083)."""
    textured_support: str = "band_checked"
    """The support of a region that is not blank (``blank_std``) but faint (``band_std``): 'all' its
    confirmed pixels; 'band_fallback': those, and when they give no accepted plane, its edge band
    alone (``support_reach``) as a blank region's; 'band': the edge band first, then all;
    'band_checked': the edge band's plane where it also explains ``min_inliers`` of all of them, else
    all. Either way its confirmed depths stay as they are (no ``deep_tolerance`` replacement).

    Why (stop 40): on hard's floor (30 views 640×480, seed 945, view 0) the confirmed pixels inside
    were 0.26 within 1 % of GT (the network's consistent guesses), those on its edge band 0.70;
    RANSAC over all of them put 0.64 of the floor within 1 % and, after 40 steps of adaptation, found
    no plane at all (0.07), where the band's plane gave 0.87. Measured by the pass rerun on the
    shipped network's maps, 'all' → 'band_checked' (band_std 0.6), within 1 % / weak / F@2: selection
    seed 931 (8 presets, 8 views 320×240) 0.6324 / 0.4663 / 0.5357 → 0.6347 / 0.4732 / 0.5367 (hard
    0.189 → 0.207; only hard, weak and facade_weak change); report seeds 991–993 (24 scenes) 0.6254 /
    0.4570 / 0.5306 → 0.6268 / 0.4609 / 0.5320 (5 scenes up, 3 down); seed 994 at 30 views 640×480
    (weak, facade_weak, lighting, hard) 0.5996 / 0.4982 / 0.6830 → 0.5960 / 0.4927 / 0.6974 (hard
    0.354 → 0.336 within 1 %, F@2 0.480 → 0.538); seed 945's hard (30 views) 0.381 / F@2 0.500 →
    0.377 / 0.612, adapted (40 steps) 0.341 / 0.394 → 0.430 / 0.667. templeSR, dinoSR and Sceaux:
    the same clouds (no faint region). 'band' (every textured region, no check): 931 +0.0034 / F@2
    +0.0022 but dinoSR's SfM agreement 0.9114 → 0.9083 and Sceaux's ground coverage 0.520 → 0.511;
    'band_fallback': 931 +0.0001."""
    iterations: int = 1000
    """RANSAC hypotheses per region."""
    vote: bool = True
    """After every view has its planes, each blank region takes the plane of another view's blank
    region that agrees better with the other views' maps (``patchrecon.plane_vote``): RANSAC in one
    view can take a wrong plane or none where the other views got the surface right. Measured by
    rerunning the pass on the same network maps (held-out seed 931, which chose the thresholds; off →
    on): shipped weights within 1 % 0.5945 → 0.6202, weak pixels 0.370 → 0.446, F@2 0.4933 → 0.5120
    (most of it on weak: 0.544 → 0.726, F@2 0.519 → 0.664; facade_weak 0.531 → 0.555, F@2 0.184 →
    0.188; the others unchanged, facade +0.0003 F@2); + ``selfsupervise`` 0.6028 → 0.6259, F@2
    0.5084 → 0.5216 (facade_weak's F@2 0.2050 → 0.2037). The demo: 0.644 → 0.774, weak 0.626 →
    0.769, F@2 0.769 → 0.811. dinoSR, templeSR: no region changed (their regions are not blank).
    Choosing each RANSAC plane among its 32 best by the spread test instead (no vote) gained less
    (within 1 % +0.0109 with pseudo-labels, 0 without) and cost hard 0.008; with the vote it added
    nothing. Fitting the planes to the refined depths of their support lost (+ ``selfsupervise``,
    weak: 0.734 → 0.697, F@2 0.677 → 0.517)."""
    refit: bool = True
    """After the sky and the refinement, the blank regions' planes are fitted again (step 1 and the
    vote, blank regions only) to the edge bands that fusion confirms on the finished maps, and their
    fills replace the first ones (``planes.refitted``); nothing else changes. The network's depth on
    a blank region's edge band is off where the edge is a silhouette against the far background or
    an occluder's (seed 931 weak: the wall's band +0.3 … +1.7 % per view); the refinement mends part
    of it (+0.0 … +1.1 %). There the wall's plane goes from +0.8 … +1.6 % to +0.5 … +1.2 % (median
    per view), and the floor's planes tilt less (pixels within 0.3 %: +5 points per view; the same
    median); most of the gain is in regions that had a plane already. Measured by rerunning the pass
    on the shipped network's maps (off → on): selection seed 931 weak within 1 % 0.689 → 0.740, F@2
    0.648 → 0.674; facade_weak 0.566 → 0.583, F@2 0.300 → 0.329; report seed 991 weak 0.683 → 0.750,
    F@2 0.602 → 0.648; facade_weak 0.539 → 0.557, F@2 0.241 → 0.262; the six presets without blank
    regions unchanged (facade: under 0.2 % of its pixels refit). All 8 presets, within 1 % / weak /
    F@2: 931 0.6229 / 0.4408 / 0.5319 → 0.6315 / 0.4669 / 0.5387, 991 0.6104 / 0.4239 / 0.5107 →
    0.6210 / 0.4560 / 0.5191. A second whole pass over the finished maps instead (planes on every
    region and the refinement again) lost within 1 % on every textured preset (931: −0.0136 in all).
    (Fitting the first planes to the refined depths of their support lost before the bf16 poses were
    fixed, with ``support_reach`` 2: see ``vote``.)"""
    vote_min: float = 0.4
    """Agreement a voted plane needs (``plane_vote.agreement``: the share of the region's (pixel,
    source) pairs within ``fusion.max_depth_error`` of the source's map). Seed 931 (weak): true planes
    0.4–0.66, wrong ones 0.01–0.08."""
    vote_margin: float = 0.05
    """... and by how much it must beat the region's own plane."""
    vote_tolerance: float = 0.0
    """Relative depth difference within which a source agrees (0: ``fusion.max_depth_error``, 1 %).
    0.3 % (which favours the more precise of two right planes) on seed 931, F@2 against 1 %: shipped
    weights −0.0037 (vote_min 0.3) / −0.0110 (0.4); + ``selfsupervise`` +0.0011 / −0.0090."""
    sky: bool = True
    """Regions that look like sky (at infinity) lose their depth."""
    sky_ratio: float = 0.5
    """Sky: the photo's mean difference to its best sources at infinity is below this share of the
    difference at the region's depth (median over the two best sources)..."""
    sky_margin: float = 2.0
    """... and at least this many grey levels below it (a blank region matches everywhere)."""


@dataclass
class DepthConfig:
    num_views: int = 5
    """N1: views per depth map, the reference included (paper's evaluation: 5)."""
    max_image_size: int = 0
    """Longest side of the depth maps (0: the workspace images' size)."""
    weights: str = "adapted"
    """'adapted' (the workspace's adapted checkpoint, else 'default'), 'default', 'none' or a path."""
    bf16: bool = True
    """bf16 autocast where supported (CUDA, CPUs with AMX/AVX-512-bf16): the convolutions in bf16,
    the geometry (poses, rays, sampling coordinates) and the softmax over depth in fp32. The shipped
    network's bf16 depth is within 0.1 % of its fp32 depth on 98 % of the pixels, median difference
    2e-6 (``test_weights``); its depth stage took 46 s against 61 s in fp32 on dinoSR (2-core AMD
    EPYC with AVX-512-bf16). Until stop 28 the relative poses were made under autocast, in bf16, and
    shifted whole views by −0.4 … +0.3 %: the differences measured then (templeSR 0.925 against
    0.949 in fp32, dinoSR 0.896 against 0.929) were that, and are gone (templeSR 0.946, dinoSR 0.922
    in bf16 since)."""
    device: str = "cpu"
    """'cpu' or 'cuda'."""
    compile_min_pixels: int = 30_000_000
    """The sweeps use the compiled sampling kernels (``model.compile_taps``, ``models/fasttaps.py``)
    only when the depth maps to compute hold at least this many pixels in all: compiling costs the
    process 6–10 s with Inductor's disk cache warm and 17 s cold, and saved at most a tenth of a
    view's time (2-core AVX2 EPYC, fp32, seconds per view eager → compiled, medians of the 3 calls
    after the first: 640×480 7.3 → 7.3, 1280×960 27.4 → 24.9). On ``make demo`` (12 views of
    480×360, 2.1 Mpx) the compiled variance cost 17.5 s of a cold first view (20.9 s against 3.4 s
    eager) and saved nothing after. Since the compiled loop also samples the sources
    (``fasttaps.fast_sampled_variance``) it saves ~a quarter of a view at 1600×1200 and 2000×1504;
    templeSR's depth stage (13 views of 640×480, 4 Mpx, compile included) came out even: 50.4 / 35.3 s
    compiled against 47.9 / 39.2 s eager (alternated), so the threshold stays. Under tcmalloc
    (``patchrecon.launch``), Inductor's disk cache warm, the same stage (network + planes pass, 2
    alternated rounds) took 45.3 / 46.0 s compiled against 49.5 / 47.0 s eager: a small gain that a
    cold cache (~13 s more, once) does not pay."""
    feature_cache_mb: float = 512.0
    """Memory (MiB) the depth stage keeps the views' 2D features in, for the next references that
    take them as sources (``models.mvsnet.FeatureCache``; 0: recompute them for every reference).
    A view is the source of ~4 others, so its features were computed 5 times: on ``make demo``
    (12 views 480×360, 9.7 MiB each in fp32) the feature net took 6.8 s of the 48.5 s of depth
    (2-core AVX2 EPYC), with the cache the network pass took 41.9 s. Same maps bit for bit."""
    keep_out_of_range: bool = False
    """Keep depths outside the view's [depth_min, depth_max] (default: they become 0 = invalid)."""
    ground_prior: bool = True
    """Pixels whose ray meets the ground (the plane under the cameras that ``views`` stores in the
    scene's meta: normal to the cameras' common up, through the lowest sparse points) get their own
    range: near end min(view's, g·(1 − m)), far end min(view's, g·(1 + m)) for the ground depth g
    along the ray and m = ``ground_margin`` — the gravel in front of a facade is searched near the
    plane, the facade above the horizon in the view's range as before. Scenes whose cameras agree
    on no up (templeSR, dinoSR) have no plane and are unchanged. Measured (shipped weights):
    Sceaux 1.51M → 1.53M points covering 0.410 → 0.507 of the photos' lower third (the peer 0.54);
    100_7103 held out (eval_heldout): coverage 0.227 → 0.235, 21.67 → 21.69 dB on the pixels both
    clouds cover, the pixels only the new one covers (gravel, lawn) at 16.5 dB (the old one's own
    at 17.5); held-out synthetic (seed 951, 8 presets) depth within 1 % 0.466 → 0.480, abs-rel 0.061 → 0.044,
    F@2 0.2953 → 0.2990 (facade_weak −0.002, hard −0.001, the rest +0.001 to +0.009)."""
    ground_margin: float = 0.25
    """Relative half-width of a ground pixel's range around the ray's ground depth."""
    confidence: str = "final"
    """The confidence written beside each depth map: 'final' (the last stage's: with 8 hypotheses it
    is above 0.5 on 96–99 % of the pixels of held-out synthetic scenes, right or wrong) or 'stages'
    (the product of the cascade stages' confidences; the Sceaux sky drops from 96 % to 15 % above
    0.5, but the share of the photos' lower third the fused cloud covers falls 0.39 → 0.34, so it is
    not the default). Held-out (seed 951, 12 views): AUC vs
    |error| < 1 % final 0.745–0.775, stages 0.744–0.774; share of correct depths among those above
    0.5: final 0.59/0.21/0.83/0.17, stages 0.65/0.28/0.85/0.23 (rich/weak/facade/hard). The fused
    F@2 mm does not move (rich 0.514 → 0.514, weak 0.206 → 0.205): the multi-view check decides."""
    planes: PlanesConfig = field(default_factory=PlanesConfig)
    """Planar completion and sky removal after the network (``depth.planes.enabled``)."""
    refine: RefineConfig = field(default_factory=RefineConfig)
    """Photometric refinement of the textured pixels after the planes (``depth.refine.enabled``, off)."""


@dataclass
class FusionConfig:
    min_consistent_views: int = 0
    """N2: sources that must agree with a pixel's depth, everywhere (paper: 4; 3 favours completeness).
    0 (default): ``rule`` decides per pixel from how many sources see it (fusion/rules.py)."""
    rule: str = "visibility"
    """Per-pixel N2 when ``min_consistent_views`` is 0: 'visibility' (N2 from the sources that see the
    point), 'dynamic' (fewer views within tighter thresholds) or 'fixed'."""
    adaptive_share: float = 0.33
    """Visibility rule: share of the sources that see a point (within ``adaptive_seen_angle``) that
    must agree: ≤ 6 → 2, 7–9 → 3, 10+ → 4. 0.3 (10 → 3) was chosen on 9 synthetic presets (seed 11,
    12 views) and three real scenes; 0.33 on seed 951 (12 views 480×360) with the photometric
    confidence on (``depth.refine.confidence``), where it was ≥ the best fixed N2 on all 8 presets;
    0.35 cost hard 0.001 and Sceaux's lower-third coverage 0.03. Since the planes' edge support
    (``PlanesConfig.support_reach``, stop 22) it is ≥ the best fixed N2 on all 9 presets of seed 951
    and of held-out seed 973 (facade_weak 0.369 ≥ 0.358 and 0.410 ≥ 0.394; hard 0.2812 = N2 = 2 on
    973): the wrong pixels it let in were the blank wall's, which now carry its plane. Before that
    (confidence off), fusion_study.py F@2 on seed 951: facade_weak 0.268 against N2 = 4's 0.285
    (facade 0.770 ≥ 0.767, weak 0.376 ≥ 0.376, hard 0.254 = N2 = 2); held-out seed 973, with the
    confidence on, already failed there (0.267 against 0.277). Tried on 951 without closing it:
    share 0.4 / 0.5 (0.270 / 0.271), the dynamic rule (0.270; weak 0.347), max_depth_error 0.005
    (0.268), seen angle 25° / 60°, no occlusion in the seen count (0.275; with share 0.4 0.277 but
    hard 0.244). Free-space violations (sources whose own depth lies > 5 % behind the point) are more
    frequent at wrong pixels, but as a condition (none allowed, or agreeing minus violating sources ≥
    the need) they raise facade_weak's kept-pixel precision only 0.681 → 0.70 (N2 = 4: 0.750) and cost
    weak 116k right pixels for 53k wrong ones (stop 21, pixel counts against GT depth). Neither did
    (stop 22) the triangulation angle of the agreeing sources, the share of kept pixels around a
    pixel, nor ignoring the sources' unconfident depths (kept pixels needing fewer than 4 sources
    were 0.50 right on facade_weak, 0.69 on weak, whatever the signal)."""
    adaptive_min: int = 2
    """Fewest agreeing sources the adaptive rules accept."""
    adaptive_max: int = 4
    """Most agreeing sources the adaptive rules ask for (the paper's N2)."""
    adaptive_angle: float = 0.0
    """Visibility rule: a source that agrees at a triangulation angle below this (degrees) counts as
    angle / adaptive_angle of a view (a short baseline confirms a wrong depth too); 0 = every source
    counts 1 (default). 15 gained 0.01–0.02 F@2 on the synthetic facades but cost the Sceaux photos
    (a real facade shot at short baselines) 81 % of their points and 0.16 of their ground coverage."""
    adaptive_seen_angle: float = 40.0
    """Visibility rule: sources that see the point at a triangulation angle above this (degrees) are
    not counted as seeing it — they rarely confirm it (foreshortening), so on an orbit they would
    raise N2 for nothing; 0 = all are counted."""
    occlusion_margin: float = 0.05
    """A source does not see a point whose depth there is this share behind the source's own depth."""
    max_reproj_error: float = 1.0
    """Pixels: reference → source → reference reprojection error allowed, at a focal length of one
    image width (``reproj_focal_scale``). Also a pixel on photos wider than 640 px, where it is a
    smaller angle: the same angle as at 640 px (1.8 px at 1280×960, 3.1 px on Sceaux's 2000 px) was
    measured and not kept (stop 46, planes, refinement and fusion rerun on the same network maps).
    Held-out seed 1015 at 1280×960 (8 presets): F@2 0.6493 → 0.6583 (+0.0090 ± 0.0098, 6 of 8
    higher: rich 0.742 → 0.752, lighting 0.702 → 0.717, hard 0.084 → 0.151; precision lower on all,
    rich 0.953 → 0.911, recall higher), but the facades lost: facade 0.833 → 0.812, facade_weak 0.580
    → 0.558. Sceaux (a facade at short baselines): 3.37M → 4.76M points, lower-third coverage 0.446 →
    0.670 (the peer 0.480), but sky points 1.1 → 2.8 % and, with photo 100_7103 held out, 22.94 →
    21.04 dB where the cloud covers it (coverage 0.378 → 0.421; 23.11 → 22.91 on the pixels both
    clouds cover, 16.7 on those only the looser one covers, 14.8 on the photo's lower third)."""
    reproj_focal_scale: bool = True
    """Scale the pixel limit by the reference's focal length / image width when above 1 (the same
    angle for every lens; ``fusion.geometry.reproj_limit``). Fusion alone on the same depth maps, no
    carving: dinoSR (f = 5.2 W) 38k → 383k points covering 0.62 → 0.97 of its silhouettes, the share
    inside every silhouette 0.864 → 0.861; templeSR (f = 2.4 W) 108k → 251k, 0.73 → 0.83, inside
    0.905 → 0.901 (OpenMVS on the same input: 333k / 0.97 / 0.90 and 155k / 0.77 / 0.95). The
    held-out synthetic scenes (f = 0.9 W) are unchanged, Sceaux (1.0 W) nearly."""
    max_depth_error: float = 0.01
    """Relative depth difference allowed after the round trip."""
    conf_threshold: float = 0.5
    """Minimum network confidence (DTU papers use 0.8–0.9 with well-trained networks)."""
    num_sources: int = 10
    """Source views checked per reference (from scene.json, best first)."""
    min_signal: float = 16.0
    """Reference pixels whose brightest channel is at most this (grey levels 0–255) are not fused:
    underexposed pixels carry no reliable photometric signal (0: off). 16 (was 2 on a 5x5
    neighbourhood, which fused a 2-px halo of the black cloth around templeSR's and dinoSR's objects):
    points inside the temple's silhouettes 0.786 → 0.905, the dino's 0.794 → 0.864 (fusion alone on
    the same depth maps); no pixel of a held-out synthetic photo is that dark."""
    backdrop: str = "auto"
    """Dark-backdrop carving (``fusion.backdrop``): points that land on the backdrop (pixels at or below
    ``min_signal``, ``backdrop_margin`` px inside it) of any photo are removed — the visual hull of an
    object shot on a black cloth. 'auto': when the median photo is at least ``backdrop_share`` that
    dark; 'carve' (always); 'keep' (never)."""
    backdrop_share: float = 0.3
    """'auto' carving needs this share of the median photo's pixels at or below ``min_signal``
    (templeSR 0.60, dinoSR 0.62; Sceaux 0.014, fountain-P11 0)."""
    backdrop_margin: int = 3
    """Pixels of the backdrop's edge that do not carve (silhouette tolerance). Fusion alone on the
    same depth maps at a 1-px round trip, share inside every silhouette / silhouette pixels covered
    (with ``reproj_focal_scale``, margin 3: templeSR 0.953 / 0.79, dinoSR 0.955 / 0.95): templeSR no carving
    0.905 / 0.731, margin 2 0.966 / 0.688, 3 0.951 / 0.693, 5 0.936 / 0.699; dinoSR 0.864 / 0.661,
    0.988 / 0.582, 0.962 / 0.590, 0.925 / 0.600 (part of the cover lost is the lit cloth, which the
    grey > 20 silhouettes count as object)."""
    normal_radius: int = 3
    """Point normals from the reference depth map: central-difference half-width and σ of the
    Gaussian averaging of the tangents, in pixels (raw differences of noisy depths are useless)."""
    merge: bool = True
    """One point per surface element: the source pixels that confirm a kept pixel are merged into its
    point (depth, colour and normal averaged; the count of views kept as the PLY property ``views``)
    and produce no point of their own."""
    merge_finer: float = 0.8
    """A source pixel is merged into the reference's point only when the source sees the surface no
    finer than this share of the reference's pixel size (depth / focal length); a source that sees it
    finer keeps its own pixels, so the cloud's density follows the finest view (0: merge all)."""
    voxel_size: float = 0.0
    """Also merge the points within this distance (scene units; 0: off): voxel averaging, then no two
    points closer than it survive (the one seen by more views wins)."""
    outlier_neighbors: int = 16
    """Statistical outlier removal (Open3D): neighbours per point (0: off)."""
    outlier_std: float = 3.0
    """A point is removed when its mean neighbour distance exceeds the cloud's mean by this many
    standard deviations (conservative: 2.0 is Open3D's usual example)."""
    cluster_views: int = 100
    """Scenes with more views than this are fused in co-visibility clusters of at most this many
    reference views (``patchrecon.clusters``): each cluster's points are voxel-merged, cleaned of
    outliers and written before the next, so memory follows the cluster, not the scene; its
    references' sources may lie in the neighbouring clusters (the overlap). 0: one cluster."""


@dataclass
class MeshConfig:
    depth: int = 9
    """Poisson octree depth."""
    density_quantile: float = 0.05
    """Vertices whose Poisson density is below this quantile are trimmed."""
    crop_to_sparse: bool = True
    """Crop the mesh to the (slightly enlarged) bounding box of the fused points."""
    crop_margin: float = 0.05
    """Enlargement of that box (share of its size per side); the box spans the 0.1–99.9 % quantiles."""
    trim_distance: float = 4.0
    """Vertices farther than this many point spacings (median nearest-neighbour distance of the cloud)
    from every fused point are removed: the skirt and the bubble Poisson closes open scenes with
    (0: off)."""
    min_views: int = 1
    """Vertices inside fewer camera frusta (in front, inside the image) than this are removed (0: off)."""
    min_points: int = 100
    """Fewer fused points than this is an error (nothing to mesh)."""
    max_points: int = 3_000_000
    """Larger clouds are subsampled (deterministically) to this many points before Poisson."""
    threads: int = 1
    """Threads of the Poisson solve (−1: all). One by default: Open3D's multi-threaded Poisson crashes
    the process now and then (a race reported in Open3D #6828 and PoissonRecon #298; a full `make
    test` here died once in five runs inside the mesh tests) and its result differs from call to call
    (Open3D #2117); with one thread the same cloud gives the same mesh."""


@dataclass
class ExecutorConfig:
    """Where the per-view work of ``depth`` and ``fuse`` runs (``patchrecon.executor``)."""

    name: str = "local"
    """'local' (in this process, one view after another; the default, no extra service) or 'ray'
    (tasks on a Ray cluster: ``pip install 'patchrecon[distributed]'``)."""
    address: str = ""
    """Ray: the cluster to join, 'auto' (the one started on this machine by `ray start`) or HOST:PORT;
    empty: the ``RAY_ADDRESS`` environment variable, else a private Ray instance on this machine that
    lives as long as the stage."""
    num_workers: int = 0
    """Ray: views processed at once (one CPU each); 0: every CPU of the cluster (of this machine for a
    private instance)."""
    object_store_mb: int = 256
    """Ray, private instance only: object-store memory in MiB (the weights and fusion's per-view
    points pass through it; Ray spills to disk beyond it)."""
    max_retries: int = 0
    """Ray: times a view is resubmitted when its worker dies (0: the view is reported lost and a rerun
    computes it; finished views are never recomputed)."""
    temp_dir: str = ""
    """Ray, private instance only: its session and logs folder (empty: a fresh one under /tmp, removed
    when the instance stops)."""


@dataclass
class PipelineConfig:
    sfm: SfMConfig = field(default_factory=SfMConfig)
    views: ViewsConfig = field(default_factory=ViewsConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    selfsup: SelfSupConfig = field(default_factory=SelfSupConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    notes: list[str] = field(default_factory=list)
    """What the run changed by itself (e.g. 'feature loss off: no VGG-16 weights')."""


PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # fast: smaller depth maps, crops and mesh; its adaptation is sized by `run` like the default's
    # (fixed steps pass its budget: the demo's 20 steps + checks took 100 s of 166 s, its 40 4 min)
    "fast": {"depth.max_image_size": 640, "mesh.depth": 8,
             "selfsup.height": 128, "selfsup.width": 160, "selfsup.max_image_size": 320,
             "depth.refine.rounds": 2},
    "quality": {"selfsup.steps": 400, "selfsup.max_minutes": 30.0, "mesh.depth": 10,
                "depth.refine.budget": 0.0},
}


def to_dict(conf: Any) -> Any:
    """Dataclass tree → plain dict (tuples as lists) for YAML/JSON."""
    if dataclasses.is_dataclass(conf):
        return {f.name: to_dict(getattr(conf, f.name)) for f in dataclasses.fields(conf)}
    if isinstance(conf, (list, tuple)):
        return [to_dict(x) for x in conf]
    return conf


def from_dict(cls: type, d: dict) -> Any:
    """Plain dict → dataclass ``cls``; unknown keys and values of the wrong type are errors naming the key.

    Example:
        >>> from_dict(FusionConfig, {"max_depth_error": 1, "num_sources": 4}).max_depth_error
        1.0
        >>> from_dict(FusionConfig, {"num_sources": "four"})
        Traceback (most recent call last):
        patchrecon.errors.PatchreconError: config key 'num_sources' of FusionConfig must be int, got 'four'
    """
    if d is None:
        d = {}
    if not isinstance(d, dict):
        raise PatchreconError(f"{cls.__name__} must be a mapping of keys to values, got {_show(d)}")
    kwargs = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k, v in d.items():
        if k not in fields:
            raise PatchreconError(f"unknown config key '{k}' for {cls.__name__}")
        sub = _dataclass_of(fields[k].type)
        kwargs[k] = from_dict(sub, v) if sub is not None else _coerce(v, fields[k], cls.__name__)
    return cls(**kwargs)


def _dataclass_of(ftype: Any) -> type | None:
    name = ftype if isinstance(ftype, str) else getattr(ftype, "__name__", "")
    obj = globals().get(name)
    return obj if dataclasses.is_dataclass(obj) else None


BOUNDS: dict[str, tuple[Callable[[float], bool], str]] = {
    "FusionConfig.max_depth_error": (lambda x: x > 0, "above 0"),
    "FusionConfig.max_reproj_error": (lambda x: x > 0, "above 0"),
    "FusionConfig.conf_threshold": (lambda x: 0 <= x <= 1, "between 0 and 1"),
    "FusionConfig.num_sources": (lambda x: x >= 1, "at least 1"),
    "FusionConfig.min_consistent_views": (lambda x: x >= 0, "at least 0"),
    "DepthConfig.num_views": (lambda x: x >= 2, "at least 2 (the reference and a source)"),
    "DepthConfig.max_image_size": (lambda x: x >= 0, "at least 0"),
}
"""'Config.key' → (test, what it asks) of the values a config file, --set or ``replace_path`` may
give (``_coerce`` checks them): outside them fusion keeps no point, or the depth stage has no
source, and nothing says why."""

_SCALARS = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,)}
_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _coerce(v: Any, f: dataclasses.Field, owner: str = "") -> Any:
    """``v`` as field ``f`` wants it (lists → tuples, ints → floats); PatchreconError when it cannot be."""
    ftype = str(f.type)
    if ftype.startswith(("tuple[", "list[")):
        item = ftype[ftype.index("[") + 1:].split(",")[0].split("]")[0].strip()
        if not isinstance(v, (list, tuple)) or not all(_fits(x, item) for x in v):
            raise PatchreconError(f"config key '{f.name}' of {owner} must be a list of {item}, "
                                  f"got {_show(v)}")
        values = [float(x) if item == "float" else x for x in v]
        return tuple(values) if ftype.startswith("tuple") else values
    if ftype == "str" and isinstance(v, (int, float)) and not isinstance(v, bool):
        return str(v)  # (--set values are parsed as YAML: sfm.camera_model=... stays text, 42 → '42')
    if ftype == "float" and isinstance(v, str) and _NUMBER.fullmatch(v.strip()):
        return float(v)  # (YAML 1.1 reads 5e-5 and 1e3, without a '.', as text)
    if ftype in _SCALARS:
        if not _fits(v, ftype):
            raise PatchreconError(f"config key '{f.name}' of {owner} must be {ftype}, got {_show(v)}")
        v = float(v) if ftype == "float" else v
        test, asked = BOUNDS.get(f"{owner}.{f.name}", (None, ""))
        if test is not None and not test(v):
            raise PatchreconError(f"config key '{f.name}' of {owner} must be {asked}, got {_show(v)}")
    return v


def _fits(v: Any, typename: str) -> bool:
    kinds = _SCALARS.get(typename)
    if kinds is None:
        return True
    if isinstance(v, bool) and typename != "bool":
        return False
    return isinstance(v, kinds)


def _show(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def replace_path(conf: Any, dotted: str, value: Any) -> None:
    """Set ``conf.a.b = value`` for ``dotted='a.b'``, checking the key exists."""
    *parents, last = dotted.split(".")
    obj = conf
    for p in parents:
        if not hasattr(obj, p):
            raise PatchreconError(f"unknown config key '{dotted}'")
        obj = getattr(obj, p)
    if not hasattr(obj, last):
        raise PatchreconError(f"unknown config key '{dotted}'")
    fields = {f.name: f for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else {}
    if last in fields and value is not None:
        value = _coerce(list(value) if isinstance(value, tuple) else value, fields[last], type(obj).__name__)
    setattr(obj, last, value)


def preset(name: str = "default") -> PipelineConfig:
    """A fresh PipelineConfig with the named preset applied."""
    if name not in PRESETS:
        raise PatchreconError(f"unknown preset '{name}' (choose from {', '.join(PRESETS)})")
    conf = PipelineConfig()
    for k, v in PRESETS[name].items():
        replace_path(conf, k, v)
    return conf


def dump_yaml(conf: PipelineConfig, path: Path) -> None:
    from .workspace import write_text_atomic

    write_text_atomic(Path(path), yaml.safe_dump(to_dict(conf), sort_keys=False))


def load_yaml(path: Path) -> PipelineConfig:
    try:
        d = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError, ValueError, RecursionError) as e:
        # (PyYAML raises ValueError for impossible dates such as 2024-02-30)
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise PatchreconError(f"cannot read config {path}: {first}") from e
    try:
        return from_dict(PipelineConfig, d)
    except PatchreconError as e:
        raise PatchreconError(f"config {path}: {e}") from e
