"""Co-visibility score of view pairs (METHOD.md), vectorised over the sparse points' tracks.

All co-observing pairs of every track are enumerated with segment arithmetic (``segment_pairs``) and
summed into a sparse (N, N) matrix: the cost is that of the pairs, without Python loops over points.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from ..config import ViewsConfig


def g_theta(theta: np.ndarray, theta0: float = 5.0, sigma1: float = 1.0, sigma2: float = 10.0) -> np.ndarray:
    """Piecewise Gaussian weight of a triangulation angle θ in degrees (peak 1 at θ0).

    Example:
        >>> [round(float(g), 4) for g in g_theta(np.array([4.0, 5.0, 15.0]))]
        [0.6065, 1.0, 0.6065]
    """
    theta = np.asarray(theta, dtype=np.float64)
    sigma = np.where(theta <= theta0, sigma1, sigma2)
    return np.exp(-((theta - theta0) ** 2) / (2.0 * sigma**2))


def segment_pairs(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs (a < b) inside consecutive segments of the given lengths, without Python loops.

    Example:
        >>> a, b = segment_pairs(np.array([3, 1, 2]))
        >>> list(zip(a.tolist(), b.tolist()))
        [(0, 1), (0, 2), (1, 2), (4, 5)]
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    total = int(lengths.sum())
    seg_start = np.cumsum(lengths) - lengths
    rank = np.arange(total) - np.repeat(seg_start, lengths)
    count = np.repeat(lengths, lengths) - 1 - rank
    first = np.repeat(np.arange(total), count)
    offset = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    return first, first + 1 + offset


def track_pair_chunks(obs_point: np.ndarray, max_pairs: int = 4_000_000):
    """Yield (a, b) observation indices of every pair of observations of one point, in chunks of tracks.

    obs_point (M,): point index of each observation. Chunks hold about ``max_pairs`` pairs (memory bound).
    """
    order = np.argsort(obs_point, kind="stable")
    pts = obs_point[order]
    if len(pts) < 2:
        return
    starts = np.flatnonzero(np.r_[True, pts[1:] != pts[:-1]])
    lengths = np.diff(np.r_[starts, len(pts)])
    npairs = lengths * (lengths - 1) // 2
    chunk = (np.cumsum(npairs) - npairs) // max_pairs
    cuts = np.flatnonzero(np.r_[True, chunk[1:] != chunk[:-1], True])
    for g0, g1 in zip(cuts[:-1], cuts[1:], strict=True):
        a, b = segment_pairs(lengths[g0:g1])
        yield order[starts[g0] + a], order[starts[g0] + b]


def covisibility(centers: np.ndarray, points: np.ndarray, obs_point: np.ndarray, obs_image: np.ndarray,
                 conf: ViewsConfig) -> tuple[sparse.csr_matrix, sparse.csr_matrix]:
    """Co-visibility scores and shared-point counts, both symmetric sparse (N, N).

    centers (N, 3) camera centres; points (P, 3); obs_point, obs_image (M,) the incidence.
    """
    n = len(centers)
    rays = centers[obs_image] - points[obs_point]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True).clip(1e-12)
    keys, sums, counts = [np.zeros(0, np.int64)], [np.zeros(0)], [np.zeros(0)]
    for a, b in track_pair_chunks(obs_point):
        ia, ib = obs_image[a], obs_image[b]
        keep = ia != ib
        a, b, ia, ib = a[keep], b[keep], ia[keep], ib[keep]
        cos = np.einsum("ij,ij->i", rays[a], rays[b]).clip(-1.0, 1.0)
        g = g_theta(np.degrees(np.arccos(cos)), conf.theta0, conf.sigma1, conf.sigma2)
        k, s, c = _reduce(np.minimum(ia, ib) * n + np.maximum(ia, ib), g, np.ones(len(g)))
        keys.append(k), sums.append(s), counts.append(c)
    k, s, c = _reduce(np.concatenate(keys), np.concatenate(sums), np.concatenate(counts))
    i, j = k // n, k % n
    rows, cols = np.r_[i, j], np.r_[j, i]
    score = sparse.csr_matrix((np.r_[s, s], (rows, cols)), shape=(n, n))
    shared = sparse.csr_matrix((np.r_[c, c], (rows, cols)), shape=(n, n))
    return score, shared


def _reduce(keys: np.ndarray, values: np.ndarray, counts: np.ndarray):
    """Sum ``values`` and ``counts`` over equal ``keys`` → (unique keys, sums, counts)."""
    uniq, inv = np.unique(keys, return_inverse=True)
    return uniq, np.bincount(inv, values, len(uniq)), np.bincount(inv, counts, len(uniq))


def ranked_row(matrix: sparse.csr_matrix, i: int, num: int) -> tuple[np.ndarray, np.ndarray]:
    """Columns and values of row i with a positive value, best first (ties: lower index), at most num."""
    s, e = matrix.indptr[i], matrix.indptr[i + 1]
    cols, vals = matrix.indices[s:e], matrix.data[s:e]
    keep = (cols != i) & (vals > 0)
    cols, vals = cols[keep], vals[keep]
    order = np.lexsort((cols, -vals))[:num]
    return cols[order], vals[order]


