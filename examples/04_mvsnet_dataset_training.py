"""An MVSNet-format dataset (DTU, BlendedMVS, ETH3D exports, or your own): import it as a
workspace (then `depth` and `fuse` run on it) and train the network on it without ground truth.

    python examples/04_mvsnet_dataset_training.py --dataset /data/blendedmvs/5a3ca9cb --steps 200
    python examples/04_mvsnet_dataset_training.py          # writes a small dataset first

An MVSNet dataset is images/00000000.jpg…, cams/00000000_cam.txt (extrinsic 4x4, intrinsic 3x3,
depth_min depth_interval [depth_num depth_max]) and pair.txt (ranked source views per view).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from patchrecon.config import PipelineConfig
from patchrecon.io import mvsnet
from patchrecon.train import train
from patchrecon.views import main as import_views


def write_mvsnet_dataset(root: Path) -> Path:
    """A synthetic scene written in the generic MVSNet layout (what a converter of yours would do)."""
    from patchrecon.scene import Scene
    from patchrecon.synthetic import generate

    src = generate("rich", root.parent / "synthetic", seed=2, num_views=5, width=320, height=256)
    scene = Scene.from_json(src / "scene.json")
    (root / "images").mkdir(parents=True, exist_ok=True)
    for i, v in enumerate(scene.views):
        shutil.copy(src / "images" / v.name, root / "images" / f"{i:08d}{Path(v.name).suffix}")
        mvsnet.write_cam(root / "cams" / mvsnet.cam_name(i), v.K, v.cam_from_world, v.depth_min, v.depth_max)
    n = len(scene.views)
    mvsnet.write_pair(root / "pair.txt", {i: ([(i + k) % n for k in (1, 2, 3)], [3.0, 2.0, 1.0])
                                          for i in range(n)})
    return root


def small_training_config(steps: int) -> PipelineConfig:
    """A small network and crops so the example trains in seconds on a CPU (drop these for real runs)."""
    conf = PipelineConfig()
    conf.model.feature_channels, conf.model.num_depths, conf.model.reg_channels = (8, 8, 4), (8, 4, 2), 4
    conf.model.channels_last = conf.model.compile_taps = False  # warm-ups cost more than a few steps
    conf.loss.w_feature = 0.0  # the VGG feature term is the slowest; keep it (1.0) for real training
    t = conf.train
    t.height, t.width, t.max_image_size, t.num_sources, t.max_steps, t.epochs = 64, 96, 160, 2, steps, 1
    t.checkpoint_every, t.bf16, t.num_threads = 0, False, 1
    return conf


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, help="an MVSNet-format scene (default: a synthetic one)")
    ap.add_argument("--out", type=Path, default=Path("example_out/04_mvsnet"))
    ap.add_argument("--steps", type=int, default=3)
    args = ap.parse_args()

    dataset = args.dataset or write_mvsnet_dataset(args.out / "dataset")
    scene_json = import_views(PipelineConfig().views, args.out / "workspace", from_mvsnet=dataset)
    print(f"imported {dataset} → {scene_json} (next: patchrecon depth {scene_json.parent})")
    ckpt = train(small_training_config(args.steps), [dataset], args.out / "training")
    print(f"trained {args.steps} steps → {ckpt} (use it: patchrecon run … --weights {ckpt})")


if __name__ == "__main__":
    main()
