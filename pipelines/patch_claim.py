"""The paper's claim, measured before any training: does the patch cost find the depth more often?

For analytic textured planes (fronto-parallel and slanted 40°, 4 sources on a ring, baseline 0.2 of the
distance) and each texture amplitude A × noise σ × patch size m, a plane sweep of 32 hypotheses
d_gt·(1 + s), s ∈ [−15 %, +15 %], is costed with the real photometric loss code, and the share of pixels
whose cheapest hypothesis lies within 2 % of the truth is printed (chance ≈ 0.125). The L1 costs scale
with the image, so without clipping only A/σ matters. Optionally also on a ``patchrecon.synthetic``
scene (needs open3d), split into weakly textured and textured pixels.

    .venv/bin/python pipelines/patch_claim.py
    .venv/bin/python pipelines/patch_claim.py --synthetic weak --synthetic rich
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from patchrecon.losses.sweep import SURFACES, plane_views, scene_views, sweep_accuracy, sweep_hits


def plane_table(amplitudes, noises, patch_sizes, surfaces, size, best_k) -> list[str]:
    """Markdown rows: surface, A, σ, A/σ, share within 2 % per m."""
    head = "| surface | A | σ | A/σ | " + " | ".join(f"m={m}" for m in patch_sizes) + " |"
    rows = [head, "|" + "---|" * (4 + len(patch_sizes))]
    print("\n".join(rows), flush=True)
    W, H = size
    for surface in surfaces:
        for A in amplitudes:
            for sigma in noises:
                v = plane_views(surface, A, sigma, width=W, height=H, focal=1.25 * W).torch()
                shares = [sweep_accuracy(v, m, best_k=best_k) for m in patch_sizes]
                ratio = f"{A / sigma:.2f}" if sigma > 0 else "inf"
                rows.append(f"| {surface} | {A:g} | {sigma:g} | {ratio} | "
                            + " | ".join(f"{x:.3f}" for x in shares) + " |")
                print(rows[-1], flush=True)
    return rows


def synthetic_table(presets, patch_sizes, size, best_k, refs=(0, 5)) -> list[str]:
    """Markdown rows for synthetic scenes: share within 2 % on weak-texture and textured pixels."""
    from patchrecon.synthetic import generate

    rows = ["| scene | view | pixels | " + " | ".join(f"m={m}" for m in patch_sizes) + " |",
            "|" + "---|" * (3 + len(patch_sizes))]
    print("\n".join(rows), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for preset in presets:
            root = generate(preset, Path(tmp) / preset, num_views=12, width=size[0], height=size[1])
            for ref in refs:
                views, weak = scene_views(root, ref)
                hits = [sweep_hits(views, m, best_k=best_k) for m in patch_sizes]
                for name, sel in (("weak", weak), ("textured", ~weak)):
                    count = int((hits[0][1] & sel).sum())
                    if count == 0:
                        continue
                    shares = [float(h[r & sel].float().mean()) for h, r in hits]
                    rows.append(f"| {preset} | {ref} | {name} ({count}) | "
                                + " | ".join(f"{x:.3f}" for x in shares) + " |")
                    print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--amplitudes", type=float, nargs="+", default=[0.0, 0.003, 0.01, 0.03, 0.1])
    ap.add_argument("--noises", type=float, nargs="+", default=[0.01, 0.03])
    ap.add_argument("--patch-sizes", type=int, nargs="+", default=[1, 3, 5])
    ap.add_argument("--surfaces", nargs="+", default=list(SURFACES), choices=list(SURFACES))
    ap.add_argument("--size", type=int, nargs=2, default=[160, 120], metavar=("W", "H"))
    ap.add_argument("--best-k", type=int, default=0, help="per-pixel best-k sources (0: mean of all 4)")
    ap.add_argument("--synthetic", action="append", default=[], help="also a patchrecon.synthetic preset")
    ap.add_argument("--synthetic-size", type=int, nargs=2, default=[320, 240], metavar=("W", "H"))
    ap.add_argument("--skip-planes", action="store_true", help="only the synthetic scenes")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    print("share of pixels whose minimum-cost hypothesis is within 2 % of the truth "
          "(32 planes, ±15 %, 4 sources; chance ≈ 0.125)\n")
    if not args.skip_planes:
        plane_table(args.amplitudes, args.noises, args.patch_sizes, args.surfaces, args.size, args.best_k)
    if args.synthetic:
        print()
        synthetic_table(args.synthetic, args.patch_sizes, args.synthetic_size, args.best_k)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
