"""Photos → dense cloud → report.html with the Python API (the same calls as `patchrecon run`).

    python examples/01_python_api.py --images my_photos/ --out out/       # your photos
    python examples/01_python_api.py                                       # a built-in synthetic scene

Without --images a small synthetic scene (patchrecon.synthetic) stands in for your photos; SfM
then estimates the poses from scratch, as it would for yours.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from patchrecon.config import preset, replace_path
from patchrecon.io.ply import read_ply
from patchrecon.pipeline import RunOptions, run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=Path, help="folder of photos (default: a synthetic scene)")
    ap.add_argument("--out", type=Path, default=Path("example_out/01_python_api"))
    ap.add_argument("--quick", action="store_true", help="tiny sizes, no adaptation (the test suite)")
    args = ap.parse_args()

    images = args.images or synthetic_photos(args.out / "photos", args.quick)
    conf = preset("fast")  # 'fast', 'default' or 'quality'; any field can be changed:
    replace_path(conf, "fusion.conf_threshold", 0.3)
    if args.quick:
        replace_path(conf, "depth.max_image_size", 160)
    ws = run(images, args.out / "recon", conf, RunOptions(adapt=not args.quick, mesh=not args.quick))

    cloud = read_ply(ws.fused_ply)
    print(f"{cloud['count']} points in {ws.fused_ply}; open {ws.root / 'report.html'} in a browser")


def synthetic_photos(root: Path, quick: bool) -> Path:
    """Render a textured synthetic scene (photos only are used; its cameras are not)."""
    from patchrecon.synthetic import generate

    (w, h), n = ((320, 240), 8) if quick else ((640, 480), 16)
    return generate("rich", root, seed=3, num_views=n, width=w, height=h) / "images"


if __name__ == "__main__":
    main()
