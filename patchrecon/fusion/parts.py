"""The driver's side of fusion: per-view parts merged in the plan's order (one point per surface).

A reference's pixels that a point of an earlier reference has merged produce no point of their own;
``Merging`` keeps those marks only for the views not fused yet (marks on a fused view are never
read again), so its memory follows the views in flight, not the scene.
"""

from __future__ import annotations

import numpy as np

from .merge import Cloud
from .view import ViewPart


class Merging:
    """Merged-pixel marks of the views still to fuse (``enabled`` False: every point stays)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.marks: dict[int, np.ndarray] = {}
        """view → (H·W,) bool: pixels already merged into a point."""
        self.fused: set[int] = set()

    def apply(self, part: ViewPart) -> tuple[Cloud, float]:
        """(the part's points whose reference pixel is not merged yet, the share of the reference's
        pixels covered: its own points and the pixels merged earlier); marks the pixels they merge.

        Example:
            >>> from patchrecon.fusion.view import Mark
            >>> c = Cloud(np.zeros((2, 3)), np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32),
            ...           np.ones(2, np.int32))
            >>> m = Merging()
            >>> a = ViewPart(0, 4, c, np.array([0, 1]), [Mark(1, 4, np.array([1]), np.array([2]))])
            >>> len(m.apply(a)[0])
            2
            >>> cloud, share = m.apply(ViewPart(1, 4, c, np.array([2, 3])))
            >>> len(cloud), share  # view 1's pixel 2 is in view 0's second point: only pixel 3 stays
            (1, 0.5)
        """
        used = self.marks.pop(part.index, None)
        self.fused.add(part.index)
        keep = np.ones(len(part.pixels), bool) if used is None else ~used[part.pixels]
        covered = np.zeros(part.size, bool)
        covered[part.pixels[keep]] = True
        if used is not None:
            covered |= used
        if self.enabled:
            for m in part.marks:
                if m.view not in self.fused:
                    self.marks.setdefault(m.view, np.zeros(m.size, bool))[m.pixels[keep[m.points]]] = True
        return part.cloud.take(keep), float(covered.mean())
