"""`patchrecon eval`: metrics against ground truth (point cloud, depth maps, visual hull)."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import app


def parse_tolerances(text: str) -> list[str]:
    """'1, 2,5' → ['1', '2', '5'] (kept as written: they are the JSON keys); each must be > 0."""
    from ..errors import PatchreconError

    items = [t.strip() for t in text.split(",") if t.strip()]
    try:
        ok = bool(items) and all(float(t) > 0 for t in items)
    except ValueError:
        ok = False
    if not ok:
        raise PatchreconError(f"--tolerances expects positive numbers separated by commas, got '{text}'")
    return items


def parse_bbox(text: str | None):
    from ..errors import PatchreconError

    if text is None:
        return None
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6:
        raise PatchreconError(f"--bbox expects x0,y0,z0,x1,y1,z1, got '{text}'")
    return [v[:3], v[3:]]


_HELP = (
    "Evaluate against ground truth; distances are in the clouds' own units.\n\n"
    "[bold]Point cloud[/] (DTU accuracy / completeness / overall; precision / recall / F-score at each "
    "tolerance): patchrecon eval CLOUD.ply --gt-points GT.ply [--tolerances 1,2,5] [--max-dist 20] "
    "[--density 0.2] [--obs-mask ObsMask.mat --plane Plane.mat | --bbox ...] --json OUT.json\n\n"
    "[bold]Depth maps[/] (abs-rel, RMSE, MAE, share within 1/2/5 %, valid share): patchrecon eval "
    "--depth-dir WS/depth --gt-depth-dir SYN/gt_depth [--region-masks SYN/weak_masks]\n\n"
    "[bold]Visual hull[/] (share of CLOUD inside the hull of the masks): patchrecon eval CLOUD.ply "
    "--masks SYN/masks --cameras SYN/gt_colmap\n\n"
    "[bold]SfM poses[/] (registered share, centre and rotation errors after a Sim(3) fit): patchrecon eval "
    "--sfm WS/sparse --gt-cameras SYN/gt_colmap\n\n"
    "Sections combine. The JSON holds the cloud metrics at the top level (accuracy, completeness, "
    "overall; precision, recall, fscore keyed by each tolerance as written) and 'depth' / 'visual_hull' "
    "objects; it is written only when every requested evaluation succeeded."
)


@app.command("eval", help=_HELP)
def eval_cmd(
    cloud: Path = typer.Argument(None, help="Reconstructed point cloud or mesh (PLY)."),
    gt_points: Path = typer.Option(None, "--gt-points", help="GT point cloud (PLY), e.g. SYN/gt_points.ply."),
    tolerances: str = typer.Option("1,2,5", "--tolerances", help="P/R/F tolerances (JSON keys as written)."),
    max_dist: float = typer.Option(20.0, "--max-dist", help="DTU outlier cap: distances ≥ this are ignored."),
    density: float = typer.Option(0.2, "--density", help="DTU thinning: min point spacing (0: off)."),
    obs_mask: Path = typer.Option(None, "--obs-mask", help="DTU ObsMask<scan>_10.mat (ObsMask, BB, Res)."),
    plane: Path = typer.Option(None, "--plane", help="DTU Plane<scan>.mat (P): GT below it is ignored."),
    bbox: str = typer.Option(None, "--bbox", help="Evaluate inside x0,y0,z0,x1,y1,z1 only."),
    depth_dir: Path = typer.Option(None, "--depth-dir", help="Depth maps (<stem>.depth.pfm), e.g. WS/depth."),
    gt_depth_dir: Path = typer.Option(None, "--gt-depth-dir", help="GT depth maps (<stem>.pfm)."),
    region_masks: Path = typer.Option(None, "--region-masks", help="Depth metrics inside <stem>.png only."),
    masks: Path = typer.Option(None, "--masks", help="Foreground masks: CLOUD vs visual hull."),
    cameras: Path = typer.Option(None, "--cameras", help="Cameras of the masks: COLMAP model or scene.json."),
    min_views: int = typer.Option(1, "--min-views", help="Visual hull: views that must see a point."),
    dilate: int = typer.Option(0, "--dilate", help="Visual hull: grow the masks by this many pixels."),
    sfm: Path = typer.Option(None, "--sfm", help="Estimated cameras: COLMAP model, workspace or scene.json."),
    gt_cameras: Path = typer.Option(None, "--gt-cameras", help="GT cameras for --sfm."),
    drop_nonfinite: bool = typer.Option(False, "--drop-nonfinite", help="Drop NaN/inf points, not fail."),
    seed: int = typer.Option(0, "--seed", help="Order of the DTU thinning."),
    json_out: Path = typer.Option(None, "--json", help="Write all results to this JSON file."),
) -> None:
    """Evaluate against ground truth (see --help)."""
    from ..errors import PatchreconError
    from ..evaluation.report import print_report, write_json

    want_cloud, want_depth, want_hull = gt_points is not None, depth_dir is not None, masks is not None
    if (sfm is None) != (gt_cameras is None):
        raise PatchreconError("--sfm and --gt-cameras go together")
    _check_combination(cloud, want_cloud, want_depth, want_hull, sfm is not None, gt_depth_dir, cameras)
    results: dict = {}
    if want_cloud:
        results.update(_cloud_metrics(cloud, gt_points, parse_tolerances(tolerances), max_dist, density,
                                      obs_mask, plane, parse_bbox(bbox), drop_nonfinite, seed))
    if want_depth:
        from ..evaluation.depth import evaluate_depth_dirs

        results["depth"] = evaluate_depth_dirs(depth_dir, gt_depth_dir, region_masks)
    if want_hull:
        results["visual_hull"] = _hull_metrics(cloud, masks, cameras, min_views, dilate, drop_nonfinite)
    if sfm is not None:
        results["poses"] = _pose_metrics(sfm, gt_cameras)
    if not results:
        raise PatchreconError("nothing to evaluate")
    print_report(results)
    if json_out is not None:
        write_json(results, json_out)


def _check_combination(cloud, want_cloud, want_depth, want_hull, want_poses, gt_depth_dir, cameras) -> None:
    from ..errors import PatchreconError

    if not (want_cloud or want_depth or want_hull or want_poses):
        raise PatchreconError("give --gt-points (cloud metrics), --depth-dir/--gt-depth-dir, "
                              "--masks/--cameras or --sfm/--gt-cameras (see patchrecon eval --help)")
    if (want_cloud or want_hull) and cloud is None:
        raise PatchreconError("--gt-points and --masks evaluate a point cloud: give CLOUD.ply")
    if cloud is not None and not (want_cloud or want_hull):
        raise PatchreconError(f"what should {cloud} be compared with? give --gt-points GT.ply or --masks")
    if want_depth and gt_depth_dir is None:
        raise PatchreconError("--depth-dir needs --gt-depth-dir")
    if want_hull and cameras is None:
        raise PatchreconError("--masks needs --cameras (COLMAP model or scene.json)")


def _cloud_metrics(cloud, gt_points, tols, max_dist, density, obs_mask, plane, bbox, drop_nonfinite, seed):
    from ..evaluation.pointcloud import evaluate_cloud, load_obs_mask, load_plane, read_points

    pts = read_points(cloud, drop_nonfinite)
    gt = read_points(gt_points, drop_nonfinite)
    return evaluate_cloud(pts, gt, tols, max_dist=max_dist, density=density,
                          obs_mask=load_obs_mask(obs_mask) if obs_mask else None,
                          plane=load_plane(plane) if plane else None, bbox=bbox, seed=seed)


def _hull_metrics(cloud, masks, cameras, min_views, dilate, drop_nonfinite):
    from ..evaluation.masks import load_cameras, load_masks, visual_hull_share
    from ..evaluation.pointcloud import read_points

    cams, ms = load_masks(masks, load_cameras(cameras))
    return visual_hull_share(read_points(cloud, drop_nonfinite), cams, ms, min_views, dilate)


def _pose_metrics(sfm: Path, gt_cameras: Path) -> dict:
    from ..errors import PatchreconError
    from ..evaluation.masks import load_cameras
    from ..evaluation.poses import evaluate_poses

    est = {c.name: c.cam_from_world for c in load_cameras(sfm)}
    gt = {c.name: c.cam_from_world for c in load_cameras(gt_cameras)}
    if not set(est) & set(gt):
        raise PatchreconError(f"no image of {sfm} matches the GT image names of {gt_cameras} "
                              f"(e.g. '{next(iter(est), '?')}' vs '{next(iter(gt), '?')}')")
    return evaluate_poses(est, gt)
