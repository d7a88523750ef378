"""Benchmark the network on this CPU: seconds per view, peak RSS, share of peak FLOP rate, training step,
and the bf16-vs-fp32 depth agreement. Not a test: numbers depend on the machine and its load.

    .venv/bin/python pipelines/bench_model.py                       # everything, default widths
    .venv/bin/python pipelines/bench_model.py --only infer --sizes 640x480 --runs 5
    .venv/bin/python pipelines/bench_model.py --preset lean

Each measurement runs in its own subprocess, so peak RSS is that configuration's own. Inputs are a
textured plane seen by V cameras (rendered here with plane-induced homographies), so the samplers
read realistic positions. The first call of every configuration is a warm-up (oneDNN creates its
kernels per shape) and is not timed; the numbers are medians over ``--runs``.

Peak FLOP rate (stated assumption): cores × clock (``cpu MHz`` of /proc/cpuinfo) × FLOP/cycle/core,
with 64 for fp32 AVX-512 (2 FMA units × 16 lanes × 2) and 1024 for bf16 AMX (one TDPBF16PS,
16×16×32 multiply-adds, every 16 cycles). Counted FLOPs are those of convolutions and matmuls
(``torch.utils.flop_counter``); sampling, softmax and element-wise work are not counted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon.config import ModelConfig  # noqa: E402
from patchrecon.models import build_model, fasttaps  # noqa: E402
from patchrecon.models.warping import inverse_warp, relative_pose  # noqa: E402
from patchrecon.utils import peak_rss_mb  # noqa: E402

PRESETS = {
    "default": {},
    "lean": {"feature_channels": (16, 8, 4), "num_depths": (32, 16, 8), "reg_channels": 8},
}


# ----------------------------------------------------------------------------------------------- scene
def _rot_y(a: float) -> torch.Tensor:
    c, s = torch.cos(torch.tensor(a)), torch.sin(torch.tensor(a))
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def plane_scene(V: int, H: int, W: int, seed: int = 0, tilt: float = 0.3, d0: float = 4.0):
    """V views of a tilted textured plane. Returns images (1, V, 3, H, W), K, E (1, V, 4, 4),
    depth_min, depth_max (1,) and the reference GT depth (1, H, W)."""
    g = torch.Generator().manual_seed(seed)
    f = 0.9 * W
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    n = torch.tensor([torch.sin(torch.tensor(tilt)), 0.0, torch.cos(torch.tensor(tilt))])  # plane n·X = c
    c = d0 * n[2]
    Es = []
    for v in range(V):
        E = torch.eye(4)
        ang = 0.08 * (v - (V - 1) / 2) if v else 0.0
        E[:3, :3] = _rot_y(-ang)
        E[:3, 3] = torch.tensor([ang * d0, 0.03 * v * (-1) ** v, 0.0])
        Es.append(E)
    texture = sum(torch.nn.functional.interpolate(torch.rand(1, 3, H // s + 1, W // s + 1, generator=g),
                                                  size=(H, W), mode="bicubic", align_corners=True) / k
                  for k, s in enumerate((2, 8, 32), 1)).clamp(0, 1.5) / 1.5
    u, v = torch.meshgrid(torch.arange(W * 1.0), torch.arange(H * 1.0), indexing="xy")
    rays = torch.linalg.inv(K) @ torch.stack([u, v, torch.ones(H, W)]).reshape(3, -1)
    images, depth_ref = [], (c / (n @ rays)).reshape(1, H, W)
    for E in Es:
        T = relative_pose(Es[0][None], E[None])  # src_from_ref
        n_s = T[0, :3, :3] @ n
        depth_s = ((c + n_s @ T[0, :3, 3]) / (n_s @ rays)).reshape(1, H, W)
        img, _ = inverse_warp(texture, depth_s, K[None], K[None], relative_pose(E[None], Es[0][None]))
        images.append(img[0])
    d = depth_ref.flatten()
    return (torch.stack(images)[None], K.expand(1, V, 3, 3).clone(), torch.stack(Es)[None],
            d.min().view(1) * 0.8, d.max().view(1) * 1.25, depth_ref)


# ------------------------------------------------------------------------------------------- machine
def peak_flops(cores: int) -> dict:
    mhz = 0.0
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.lower().startswith("cpu mhz"):
            mhz = float(line.split(":")[1])
            break
    ghz = (mhz or 2000.0) / 1000
    return {"cores": cores, "ghz": ghz, "fp32": cores * ghz * 64e9, "bf16": cores * ghz * 1024e9}


def count_flops(fn) -> float:
    """FLOPs of convolutions / matmuls in ``fn()``, including the fused oneDNN inference convolutions."""
    from torch.utils.flop_counter import FlopCounterMode, conv_flop_count

    def fused(transposed):
        def count(x_shape, w_shape, *args, out_shape=None, **kwargs) -> int:
            return conv_flop_count(list(x_shape), list(w_shape), list(out_shape), transposed=transposed)

        return count

    mkl = torch.ops.mkldnn
    mapping = {mkl._convolution_pointwise: fused(False), mkl._convolution_transpose_pointwise: fused(True)}
    counter = FlopCounterMode(display=False, custom_mapping=mapping)
    with counter:
        fn()
    return float(counter.get_total_flops())


# ------------------------------------------------------------------------------------- measurements
def model_conf(args) -> ModelConfig:
    return ModelConfig(backbone=args.backbone, **PRESETS[args.preset])


def run_infer(args, W: int, H: int) -> dict:
    model = build_model(model_conf(args)).eval()
    fasttaps.set_enabled(model.conf.compile_taps)  # the compiled sweeps, as the depth stage's large runs
    inputs = plane_scene(args.views, H, W)[:5]
    bf16 = args.dtype == "bf16"

    def fwd():
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return model(*inputs)

    fwd()  # warm-up: oneDNN kernel creation
    walls, cpus = [], []
    for _ in range(args.runs):
        t, c = time.perf_counter(), time.process_time()
        fwd()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    flops = count_flops(fwd)
    wall = statistics.median(walls)
    return {"what": "infer", "size": f"{W}x{H}", "views": args.views, "dtype": args.dtype,
            "s_per_view": round(wall, 3), "cpu_s": round(statistics.median(cpus), 3),
            "runs": [round(x, 3) for x in walls], "gflop": round(flops / 1e9, 1),
            "gflop_per_s": round(flops / wall / 1e9, 1), "peak_rss_mb": round(peak_rss_mb())}


def run_train(args, W: int, H: int) -> dict:
    model = build_model(model_conf(args)).train()
    inputs = plane_scene(args.train_views, H, W)[:5]

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.dtype == "bf16"):
            out = model(*inputs)
        loss = out["depth"].mean() + sum(s["depth"].mean() for s in out["stages"])  # dummy loss
        loss.backward()
        model.zero_grad(set_to_none=True)

    step()
    walls = []
    for _ in range(max(1, args.runs - 1)):
        t = time.perf_counter()
        step()
        walls.append(time.perf_counter() - t)
    return {"what": "train", "size": f"{W}x{H}", "views": args.train_views, "dtype": args.dtype,
            "s_per_step": round(statistics.median(walls), 3), "runs": [round(x, 3) for x in walls],
            "peak_rss_mb": round(peak_rss_mb())}


def run_accuracy(args, W: int, H: int) -> dict:
    """Train the net briefly (L1 to the GT depth of random planes) so its probabilities are peaked,
    then compare bf16 and fp32 depth on a held-out plane."""
    torch.manual_seed(0)
    model = build_model(model_conf(args)).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for i in range(args.accuracy_steps):
        *inputs, gt = plane_scene(3, 128, 160, seed=100 + i, tilt=0.6 * (i % 5) / 4, d0=3.0 + i % 3)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(*inputs)
        loss = sum(torch.nn.functional.interpolate(gt[:, None], size=s["depth"].shape[-2:], mode="bilinear")
                   [:, 0].sub(s["depth"]).abs().mean() for s in out["stages"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    *inputs, gt = plane_scene(args.views, H, W, seed=7, tilt=0.25, d0=4.0)
    res = {}
    with torch.inference_mode():
        for name, on in (("fp32", False), ("bf16", True)):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=on):
                res[name] = model(*inputs)
    interval = float((inputs[4] - inputs[3]) / (model.conf.num_depths[0] * model.conf.interval_ratios[0]))
    valid = gt > 0
    diff = (res["bf16"]["depth"] - res["fp32"]["depth"]).abs()[valid]
    err = {k: (v["depth"] - gt).abs()[valid] for k, v in res.items()}
    q = torch.tensor([0.5, 0.9, 0.99])
    return {"what": "accuracy", "size": f"{W}x{H}", "train_steps": args.accuracy_steps,
            "base_interval": round(interval, 5),
            "bf16_vs_fp32_abs_q50_q90_q99": [round(x, 5) for x in diff.quantile(q).tolist()],
            "bf16_vs_fp32_in_base_intervals_q50_q90": [round(x / interval, 3)
                                                       for x in diff.quantile(q[:2]).tolist()],
            "fp32_abs_err_median": round(err["fp32"].median().item(), 5),
            "bf16_abs_err_median": round(err["bf16"].median().item(), 5),
            "conf_abs_diff_median": round((res["bf16"]["confidence"] - res["fp32"]["confidence"]).abs()
                                          .median().item(), 5)}


# --------------------------------------------------------------------------------------------- driver
def one(args) -> None:
    torch.set_num_threads(args.threads)
    W, H = (int(x) for x in args.size.split("x"))
    fn = {"infer": run_infer, "train": run_train, "accuracy": run_accuracy}[args.one]
    print(json.dumps(fn(args, W, H)), flush=True)


def spawn(args, what: str, size: str, extra: list[str] | None = None) -> dict | None:
    cmd = [sys.executable, __file__, "--one", what, "--size", size, "--backbone", args.backbone,
           "--preset", args.preset, "--views", str(args.views), "--train-views", str(args.train_views),
           "--runs", str(args.runs), "--threads", str(args.threads), "--dtype", args.dtype,
           "--accuracy-steps", str(args.accuracy_steps)] + (extra or [])
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if proc.returncode != 0:
        print(f"{what} {size}: failed (rc {proc.returncode})\n{proc.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backbone", default="casmvsnet")
    p.add_argument("--preset", default="default", choices=sorted(PRESETS))
    p.add_argument("--sizes", default="640x480,1600x1200")
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--train-views", type=int, default=4)
    p.add_argument("--train-size", default="640x480")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    p.add_argument("--accuracy-steps", type=int, default=60)
    p.add_argument("--accuracy-size", default="320x256")
    p.add_argument("--only", default="infer,train,accuracy")
    p.add_argument("--one", default="", help=argparse.SUPPRESS)
    p.add_argument("--size", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        return one(args)
    peak = peak_flops(args.threads)
    print(f"# {args.backbone} preset={args.preset} {args.dtype} threads={args.threads}; peak assumption: "
          f"{peak['cores']} cores x {peak['ghz']:.2f} GHz -> fp32 AVX-512 {peak['fp32'] / 1e9:.0f} GFLOP/s, "
          f"bf16 AMX {peak['bf16'] / 1e9:.0f} GFLOP/s; load average {os.getloadavg()[0]:.1f}")
    todo = args.only.split(",")
    if "infer" in todo:
        for size in args.sizes.split(","):
            r = spawn(args, "infer", size)
            if r:
                r["share_of_peak"] = round(r["gflop_per_s"] * 1e9 / peak[args.dtype], 4)
                r["share_of_fp32_peak"] = round(r["gflop_per_s"] * 1e9 / peak["fp32"], 4)
                print(json.dumps(r), flush=True)
    if "train" in todo:
        r = spawn(args, "train", args.train_size)
        if r:
            print(json.dumps(r), flush=True)
    if "accuracy" in todo:
        r = spawn(args, "accuracy", args.accuracy_size)
        if r:
            print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
