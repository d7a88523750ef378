"""Agreement of a workspace's depth maps with its own SfM points: for every track observation (a
sparse point in a view of its track, mean reprojection error ≤ 2 px, inside the view's depth range)
the depth map's value at the nearest pixel against the point's camera z. A scene without GT depth
(templeSR through plain SfM) still gets a depth check this way — the points are triangulated from
feature matches, independently of the network.

    .venv/bin/python pipelines/eval_sparse.py WS [--tolerance 0.01]

Prints the share of observations within the tolerance (an invalid depth counts as a miss), the share
with a valid depth, and the per-view spread; writes WS/eval_sparse.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def sparse_agreement(ws_root: Path, tolerance: float = 0.01) -> dict:
    """{'within': share of observations with |depth − z| < tolerance · z, 'valid': share with a depth,
    'observations': n, 'views': {stem: within}}."""
    from patchrecon.io.pfm import read_pfm
    from patchrecon.pseudo import sfm_labels
    from patchrecon.scene import Scene
    from patchrecon.workspace import Workspace

    ws = Workspace(ws_root)
    scene = Scene.from_json(ws.scene_json)
    maps = {i: read_pfm(ws.depth_path(v.stem)) for i, v in enumerate(scene.views)
            if ws.depth_path(v.stem).exists()}
    points = sfm_labels(ws, scene, {i: d.shape[:2] for i, d in maps.items()})
    hits = valid = total = 0
    views = {}
    for i, p in points.items():
        ok, has = p.agreement(maps[i], tolerance)
        hits, valid, total = hits + int(ok.sum()), valid + int(has.sum()), total + len(ok)
        views[scene.views[i].stem] = round(float(ok.mean()), 4)
    return {"within": hits / max(total, 1), "valid": valid / max(total, 1), "observations": total,
            "tolerance": tolerance, "views": views}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ws", type=Path)
    p.add_argument("--tolerance", type=float, default=0.01)
    args = p.parse_args(argv)
    res = sparse_agreement(args.ws, args.tolerance)
    (args.ws / "eval_sparse.json").write_text(json.dumps(res, indent=1))
    v = list(res["views"].values()) or [0.0]
    print(f"{res['observations']} SfM observations: {res['within']:.4f} within {args.tolerance:.0%} of the "
          f"depth maps, {res['valid']:.4f} with a depth; per view {min(v):.3f}–{max(v):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
