"""Benchmark one training step (forward + default loss + backward + Adam) per speed variant.

    .venv/bin/python pipelines/bench_train_step.py --sizes 160x128,640x512 --steps 5
    .venv/bin/python pipelines/bench_train_step.py --variants fp32,bf16 --threads 1 --profile

The sample is what ``data.MVSDataset`` yields (tests/test_train.py): a reference group and a
best-source group of 1 + ``--sources`` views each, here of a textured tilted plane rendered with
plane-induced homographies (``bench_model.plane_scene``: plausible cameras and depth ranges), so the
network sees batch 2 as in ``Trainer.step``. Default ``casmvsnet`` and ``LossConfig`` but for
``loss.w_feature`` (``--w-feature``, 0 by default: the VGG term needs weights).

Variants (one ``Trainer`` per variant and thread count, same initial weights, all in one process):
    fp32       the defaults (channels-last 2D/3D, compiled taps, ``costvolume.FAST_SPLAT``)
    fp32-ref   fp32 with the reference table-gradient splat (``warping.splat_taps``)
    bf16       ``TrainConfig.bf16`` (bf16 autocast; 3D weight gradients in float32, models/cpu_conv.py)
    no-cl      ``ModelConfig.channels_last = False`` (contiguous 2D and 3D layouts)
    compile    fp32 with ``torch.compile`` of the 2D feature network (FPN)
Each variant runs at every ``--threads`` count. After one warm-up step per variant (oneDNN kernel
creation, Inductor compiles), the timed steps are interleaved (A B C A B C …) so slow drifts of a
shared machine's load hit every variant alike; reported: median wall and CPU seconds per step, the
ratio to fp32 at the same thread count, and the peak RSS seen during that variant's steps (sampled
every 5 ms; the process holds every variant's model, which is small). Not a test: numbers depend on
the machine and its load (printed).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import threading
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_model import plane_scene  # noqa: E402

from patchrecon import train as tr  # noqa: E402
from patchrecon.config import PipelineConfig  # noqa: E402
from patchrecon.models import build_model, costvolume  # noqa: E402

VARIANTS = ("fp32", "fp32-ref", "bf16", "no-cl", "compile")


def sample(W: int, H: int, sources: int, seed: int = 0) -> dict:
    """A training sample (batch 1): reference group views 0, 1..S; best-source group 1, 0, 2..S−1, S+1."""
    images, K, E, dmin, dmax, _ = plane_scene(sources + 2, H, W, seed=seed)
    ref = list(range(sources + 1))
    best = [1, 0] + list(range(2, sources)) + [sources + 1]
    b = {"images": images[:, ref], "K": K[:, ref], "cam_from_world": E[:, ref], "depth_min": dmin,
         "depth_max": dmax}
    b.update({"best_images": images[:, best], "best_K": K[:, best], "best_cam_from_world": E[:, best],
              "best_depth_min": dmin, "best_depth_max": dmax})
    return b


def variant_conf(name: str, w_feature: float) -> PipelineConfig:
    conf = PipelineConfig()
    conf.loss.w_feature = w_feature
    conf.train.bf16 = name == "bf16"
    conf.model.channels_last = name != "no-cl"
    return conf


def make(name: str, w_feature: float, init: dict) -> tr.Trainer:
    conf = variant_conf(name, w_feature)
    model = build_model(conf.model)
    model.load_state_dict(init)
    if not conf.model.channels_last:
        for p in model.parameters():
            p.data = p.data.contiguous()
    t = tr.make_trainer(conf, model, conf.train.lr)
    if name == "compile":
        model.features = torch.compile(model.features)
    return t


class PeakRss:
    """Peak resident set size (MiB) while active, sampled from /proc/self/statm every 5 ms."""

    def __init__(self) -> None:
        self.peak, self._on = 0.0, False
        self._page = os.sysconf("SC_PAGE_SIZE") / 2**20

    def _run(self) -> None:
        while self._on:
            with open("/proc/self/statm") as f:
                self.peak = max(self.peak, int(f.read().split()[1]) * self._page)
            time.sleep(0.005)

    def __enter__(self):
        self._on = True
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._on = False
        self._t.join()


def timed_step(t: tr.Trainer, name: str, batch: dict, threads: int) -> tuple[float, float, float, float]:
    """(wall s, CPU s, peak RSS MiB, total loss) of one step of variant ``name``."""
    torch.set_num_threads(threads)
    costvolume.FAST_SPLAT[0] = name != "fp32-ref"
    try:
        with PeakRss() as rss:
            w, c = time.perf_counter(), time.process_time()
            terms = t.step(batch)
            w, c = time.perf_counter() - w, time.process_time() - c
    finally:
        costvolume.FAST_SPLAT[0] = True
    return w, c, rss.peak, terms["total"]


def profile_step(t: tr.Trainer, batch: dict, threads: int, rows: int) -> str:
    from torch.profiler import ProfilerActivity, profile

    torch.set_num_threads(threads)
    with profile(activities=[ProfilerActivity.CPU]) as p:
        t.step(batch)
    return p.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=40)


def bench_size(args, W: int, H: int) -> list[dict]:
    batch = sample(W, H, args.sources)
    torch.manual_seed(0)
    init = build_model(variant_conf("fp32", args.w_feature).model).state_dict()
    runs = [(v, n) for v in args.variants.split(",") for n in (int(x) for x in args.threads.split(","))]
    trainers, failed, res = {}, {}, {}
    for v, n in runs:  # warm-up (kernel creation, compiles); a variant that fails is reported
        try:
            trainers[(v, n)] = make(v, args.w_feature, copy.deepcopy(init))
            t0 = time.perf_counter()
            timed_step(trainers[(v, n)], v, batch, n)
            print(f"# {W}x{H} {v} threads {n}: warm-up {time.perf_counter() - t0:.1f} s", flush=True)
            res[(v, n)] = []
        except Exception as e:  # noqa: BLE001 (the table names the error)
            failed[(v, n)] = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
            print(f"# {W}x{H} {v} threads {n}: FAILED {failed[(v, n)]}", flush=True)
    for i in range(args.steps):
        for key in res:
            res[key].append(timed_step(trainers[key], key[0], batch, key[1]))
            print(f"# {W}x{H} {key[0]} threads {key[1]} step {i}: {res[key][-1][0]:.2f} s wall, "
                  f"{res[key][-1][1]:.2f} s CPU", flush=True)
    out = []
    for (v, n), steps in res.items():
        wall, cpu = statistics.median(s[0] for s in steps), statistics.median(s[1] for s in steps)
        out.append({"size": f"{W}x{H}", "variant": v, "threads": n, "s_per_step": round(wall, 3),
                    "cpu_s_per_step": round(cpu, 3), "runs": [round(s[0], 2) for s in steps],
                    "peak_rss_mb": round(max(s[2] for s in steps)),
                    "loss_first_last": [round(steps[0][3], 5), round(steps[-1][3], 5)]})
    for r in out:
        base = next((b for b in out if b["variant"] == "fp32" and b["threads"] == r["threads"]), None)
        r["ratio_to_fp32"] = round(r["s_per_step"] / base["s_per_step"], 3) if base else None
    out += [{"size": f"{W}x{H}", "variant": v, "threads": n, "failed": e} for (v, n), e in failed.items()]
    if args.profile and (prof := next((k for k in res if k[0] == "fp32"), None)):
        print(f"# torch.profiler, fp32, {W}x{H}, {prof[1]} thread(s), one step:\n"
              + profile_step(trainers[prof], batch, prof[1], args.profile_rows), flush=True)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="160x128,640x512", help="WxH list")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--threads", default="1,2", help="torch thread counts, each variant at each")
    p.add_argument("--steps", type=int, default=5, help="timed steps per variant (after one warm-up)")
    p.add_argument("--sources", type=int, default=4)
    p.add_argument("--w-feature", type=float, default=0.0)
    p.add_argument("--profile", action="store_true", help="torch.profiler top ops of one fp32 step")
    p.add_argument("--profile-rows", type=int, default=25)
    args = p.parse_args()
    print(f"# torch {torch.__version__}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; "
          f"{args.sources} sources, batch 1 (network batch 2), loss.w_feature={args.w_feature}", flush=True)
    for size in args.sizes.split(","):
        W, H = (int(x) for x in size.split("x"))
        for r in bench_size(args, W, H):
            print(json.dumps(r), flush=True)
    print(f"# load average at the end {os.getloadavg()[0]:.1f}", flush=True)


if __name__ == "__main__":
    main()
