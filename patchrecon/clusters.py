"""Co-visibility clusters of views, so that large scenes are processed in bounded pieces.

As CMVS and OpenMVS split a scene: the views are grouped into clusters of at most K *reference*
views that see the same surfaces (scene.json's sources, best first, are the co-visibility graph); a
cluster reads the maps of its references and of their sources, some of which belong to the
neighbouring clusters — the overlap. Fusion finishes (voxel merge, outlier removal) and writes one
cluster before it starts the next (``FusionConfig.cluster_views``).

Growth: from the lowest-numbered view not yet taken, repeatedly add the view with the strongest
links into the cluster (a link i–s weighs 1 / (rank + 1) for s the rank-th source of i, both ways
summed; ties to the lower index) until K views; a cluster whose component runs out continues from
the next untaken view. Inside a cluster the views keep the scene's order (fusion merges the
references' points in that order: the closer it stays to the one-piece order, the closer the cloud).
"""

from __future__ import annotations

from collections import defaultdict


def link_weights(sources: dict[int, list[int]]) -> dict[int, dict[int, float]]:
    """Undirected co-visibility weights between the views of ``sources`` (view → its sources, best
    first); links to views outside ``sources`` are dropped.

    Example:
        >>> link_weights({0: [1], 1: [0, 2], 2: [1]})[1]
        {0: 2.0, 2: 1.5}
    """
    w: dict[int, dict[int, float]] = defaultdict(dict)
    for i, src in sources.items():
        for rank, s in enumerate(src):
            if s == i or s not in sources:
                continue
            w[i][s] = w[i].get(s, 0.0) + 1.0 / (rank + 1)
            w[s][i] = w[s].get(i, 0.0) + 1.0 / (rank + 1)
    return {i: dict(sorted(n.items())) for i, n in w.items()}


def cluster_views(sources: dict[int, list[int]], max_views: int) -> list[list[int]]:
    """The views of ``sources`` in clusters of at most ``max_views``, each in index order; one
    cluster when ``max_views`` is 0 or the scene is not larger.

    Example:
        >>> ring = {i: [(i + 1) % 6, (i - 1) % 6] for i in range(6)}
        >>> cluster_views(ring, 3)
        [[0, 1, 2], [3, 4, 5]]
        >>> cluster_views(ring, 0)
        [[0, 1, 2, 3, 4, 5]]
    """
    views = sorted(sources)
    if max_views <= 0 or len(views) <= max_views:
        return [views]
    weights, taken, clusters = link_weights(sources), set(), []
    untaken = iter(views)
    while len(taken) < len(views):
        cluster: list[int] = []
        gain: dict[int, float] = {}
        while len(cluster) < max_views and len(taken) < len(views):
            j = _best(gain) if gain else next(v for v in untaken if v not in taken)
            gain.pop(j, None)
            cluster.append(j)
            taken.add(j)
            for n, w in weights.get(j, {}).items():
                if n not in taken:
                    gain[n] = gain.get(n, 0.0) + w
        clusters.append(sorted(cluster))
    return clusters


def _best(gain: dict[int, float]) -> int:
    """The candidate with the largest gain, the lowest index among equals."""
    return min(gain, key=lambda j: (-gain[j], j))


def cluster_reads(cluster: list[int], sources: dict[int, list[int]]) -> set[int]:
    """The views whose maps a cluster reads: its references and their sources.

    Example:
        >>> sorted(cluster_reads([0, 1], {0: [1, 2], 1: [0, 3]}))
        [0, 1, 2, 3]
    """
    return set(cluster).union(*(sources.get(i, []) for i in cluster))
