"""Co-visibility clusters: a partition into pieces of at most K views that follow the source graph,
and fusion in clusters gives the per-pixel verdicts of fusion in one piece."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from patchrecon import fusion
from patchrecon.clusters import cluster_reads, cluster_views
from patchrecon.config import FusionConfig
from patchrecon.io.ply import read_ply

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_fusion", REPO / "pipelines" / "bench_fusion.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def _strip(n: int, k: int = 6) -> dict[int, list[int]]:
    """A street: view i sees its k nearest neighbours along the strip, nearest first."""
    return {i: sorted((j for j in range(n) if j != i), key=lambda j: (abs(j - i), j))[:k] for i in range(n)}


@pytest.mark.parametrize("n,k", [(50, 10), (37, 8), (12, 100)])
def test_clusters_partition_the_views_in_contiguous_pieces(n, k):
    sources = _strip(n)
    clusters = cluster_views(sources, k)
    flat = [v for c in clusters for v in c]
    assert sorted(flat) == list(range(n)) and len(flat) == n
    assert all(len(c) <= k for c in clusters) and len(clusters) == -(-n // k)
    for c in clusters:  # along a strip a co-visibility cluster is a run of neighbours
        assert max(c) - min(c) == len(c) - 1, c
        assert len(cluster_reads(c, sources)) <= len(c) + 6  # the overlap: three views on each side


def test_a_cluster_grows_through_its_own_scene_first():
    a = {i: [j for j in range(10) if j != i][:4] for i in range(10)}
    b = {i + 10: [j + 10 for j in range(10) if j != i][:4] for i in range(10)}
    clusters = cluster_views({**a, **b}, 10)
    assert sorted(map(sorted, clusters)) == [list(range(10)), list(range(10, 20))]


def test_fusion_in_clusters_keeps_every_pixel_verdict(tmp_path):
    ws = bench.make_workspace(tmp_path / "ws", 12, 80, 60, noise=0.002, seed=4)
    plain = {"merge": False, "outlier_neighbors": 0}
    one = read_ply(fusion.main(FusionConfig(**plain), ws.root, overwrite=True))["xyz"]
    four = read_ply(fusion.main(FusionConfig(cluster_views=4, **plain), ws.root, overwrite=True))["xyz"]
    assert ws.read_summary()["fuse"]["clusters"] == 3
    np.testing.assert_array_equal(np.unique(one, axis=0), np.unique(four, axis=0))  # another order only
    merged = len(read_ply(fusion.main(FusionConfig(), ws.root, overwrite=True))["xyz"])
    clustered = len(read_ply(fusion.main(FusionConfig(cluster_views=4), ws.root, overwrite=True))["xyz"])
    # merging depends on the references' order (which view's point a surface element becomes): in
    # clusters of 4 of these 12 views, 13894 → 14492 merged points before outlier removal (+4.3 %),
    # exactly what one piece gives in the clusters' order; 13570 → 14171 after it (observed)
    assert abs(clustered / merged - 1) < 0.06, (merged, clustered)
