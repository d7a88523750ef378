"""Camera poses of an SfM run against ground-truth cameras.

SfM fixes the world only up to a similarity, so the estimated camera centres are first mapped onto
the GT centres by the least-squares Sim(3) (Umeyama 1991). Reported per run: the share of GT images
registered, the centre error (absolute, in GT units, and in % of the GT camera extent = the largest
distance between two GT centres) and the rotation error in degrees, after that alignment.
Poses are (3, 4) world→camera [R|t] matrices keyed by image name.
"""

from __future__ import annotations

import numpy as np

from ..errors import PatchreconError


def umeyama(src: np.ndarray, dst: np.ndarray,
            with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity with ``dst ≈ s · R @ src + t``; src, dst (N, 3), N ≥ 3 non-collinear.

    Returns (s, R (3, 3), t (3,)).

    Example:
        >>> src = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
        >>> R = np.array([[0., -1, 0], [1, 0, 0], [0, 0, 1]])
        >>> s, R_fit, t = umeyama(src, 2 * src @ R.T + [1, 2, 3])
        >>> round(s, 6), np.allclose(R_fit, R), np.round(t, 6).tolist()
        (2.0, True, [1.0, 2.0, 3.0])
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise PatchreconError(f"umeyama needs two (N, 3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """(3,) centre of a (3, 4) world→camera matrix.

    Example:
        >>> camera_center(np.hstack([np.eye(3), [[1.], [2], [3]]])).tolist()
        [-1.0, -2.0, -3.0]
    """
    E = np.asarray(cam_from_world, np.float64)
    return -E[:3, :3].T @ E[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of rotation matrix ``R`` in degrees (atan2 form: exact for small angles too).

    Example:
        >>> round(rotation_angle_deg(np.array([[0., -1, 0], [1, 0, 0], [0, 0, 1]])), 6)
        90.0
    """
    R = np.asarray(R, np.float64)
    sin = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos = 0.5 * (np.trace(R) - 1.0)
    return float(np.degrees(np.arctan2(sin, cos)))


def camera_extent(centers: np.ndarray) -> float:
    """Largest distance between two camera centres (N, 3).

    Example:
        >>> camera_extent(np.array([[0., 0, 0], [3, 4, 0], [1, 1, 0]]))
        5.0
    """
    c = np.asarray(centers, np.float64)
    return float(np.sqrt(((c[:, None] - c[None]) ** 2).sum(-1)).max())


def evaluate_poses(est: dict[str, np.ndarray], gt: dict[str, np.ndarray]) -> dict:
    """Compare estimated and GT poses (name → (3, 4) world→camera) after a Sim(3) fit of the centres.

    Returns registered (GT images with an estimate), num_gt, registered_share, extent (GT units),
    scale (of the fit), and median / mean / max of ``center_error`` (GT units), ``center_error_pct``
    (% of extent) and ``rotation_error_deg``; ``per_image`` holds both errors by name.
    """
    names = sorted(set(est) & set(gt))
    if len(names) < 3:
        raise PatchreconError(f"pose evaluation needs >= 3 images in both sets, {len(names)} are shared")
    c_est = np.stack([camera_center(est[n]) for n in names])
    c_gt = np.stack([camera_center(gt[n]) for n in names])
    s, R, t = umeyama(c_est, c_gt)
    center_err = np.linalg.norm(s * c_est @ R.T + t - c_gt, axis=1)
    rot_err = np.array([_rotation_error(est[n], gt[n], R) for n in names])
    extent = camera_extent(np.stack([camera_center(p) for p in gt.values()]))
    out = {"registered": len(names), "num_gt": len(gt), "registered_share": len(names) / len(gt),
           "extent": extent, "scale": s}
    for key, err in (("center_error", center_err), ("center_error_pct", 100.0 * center_err / extent),
                     ("rotation_error_deg", rot_err)):
        out.update({f"median_{key}": float(np.median(err)), f"mean_{key}": float(err.mean()),
                    f"max_{key}": float(err.max())})
    out["per_image"] = {n: {"center_error": float(ce), "rotation_error_deg": float(re)}
                        for n, ce, re in zip(names, center_err, rot_err, strict=True)}
    return out


def _rotation_error(est: np.ndarray, gt: np.ndarray, R_world: np.ndarray) -> float:
    """Angle between GT and estimated camera orientation once the estimate's world is rotated by R_world.

    With X_gt = s·R_world·X_est + t, the estimate's world→camera rotation in GT world is R_est·R_worldᵀ.
    """
    R_est = np.asarray(est, np.float64)[:3, :3] @ R_world.T
    return rotation_angle_deg(np.asarray(gt, np.float64)[:3, :3] @ R_est.T)
