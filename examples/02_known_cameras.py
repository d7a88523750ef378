"""Known cameras from another tool (a robot, a rig, Metashape, your own calibration): write them
as a COLMAP text model, then reconstruct with them; SfM only triangulates (no pose estimation).

    python examples/02_known_cameras.py            # poses of a synthetic scene stand in for yours

Your tool gives, per photo, the intrinsics (fx, fy, cx, cy in pixels, pixel centre of the top-left
pixel at (0, 0) as in OpenCV) and a camera-to-world 4x4 matrix (x right, y down, z forward).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from patchrecon.config import preset
from patchrecon.pipeline import RunOptions, run


def write_colmap_model(folder: Path, cameras: dict[str, tuple[np.ndarray, np.ndarray, int, int]]) -> Path:
    """{photo name: (K 3x3, cam_to_world 4x4, width, height)} → folder/cameras.txt, images.txt,
    points3D.txt (COLMAP text format, PINHOLE; COLMAP puts the top-left pixel centre at 0.5)."""
    folder.mkdir(parents=True, exist_ok=True)
    cams, imgs = [], []
    for i, (name, (K, cam_to_world, w, h)) in enumerate(sorted(cameras.items()), start=1):
        cams.append(f"{i} PINHOLE {w} {h} {K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}")
        world_to_cam = np.linalg.inv(cam_to_world)
        qw, qx, qy, qz = quaternion(world_to_cam[:3, :3])
        tx, ty, tz = world_to_cam[:3, 3]
        imgs += [f"{i} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {i} {name}", ""]  # second line: no 2D points
    (folder / "cameras.txt").write_text("\n".join(cams) + "\n")
    (folder / "images.txt").write_text("\n".join(imgs) + "\n")
    (folder / "points3D.txt").write_text("")
    return folder


def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix (w ≥ 0)."""
    w = np.sqrt(max(0.0, 1 + np.trace(R))) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z]) / np.linalg.norm([w, x, y, z])
    return tuple(q.tolist())


def poses_from_your_tool(scene_root: Path) -> dict:
    """Stand-in for your tool's export: the synthetic scene's exact cameras."""
    from patchrecon.scene import Scene

    out = {}
    for v in Scene.from_json(scene_root / "scene.json").views:
        cam_to_world = np.linalg.inv(np.vstack([v.cam_from_world, [0, 0, 0, 1]]))
        out[v.name] = (v.K, cam_to_world, v.width, v.height)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("example_out/02_known_cameras"))
    ap.add_argument("--quick", action="store_true", help="stop after sfm + views (the test suite)")
    args = ap.parse_args()
    from patchrecon.synthetic import generate

    scene = generate("rich", args.out / "scene", seed=4, num_views=6, width=320, height=240)
    model = write_colmap_model(args.out / "my_cameras", poses_from_your_tool(scene))
    if args.quick:
        from patchrecon import sfm, views

        conf = preset("fast")
        sfm.main(conf.sfm, scene / "images", args.out / "recon", cameras=model)
        views.main(conf.views, args.out / "recon")
        print(f"cameras {model} → {args.out / 'recon' / 'scene.json'}")
        return
    ws = run(scene / "images", args.out / "recon", preset("fast"), RunOptions(cameras=model))
    print(f"open {ws.root / 'report.html'}")


if __name__ == "__main__":
    main()
