"""What the report and the viewer show, and how much of it (sizes a browser handles)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ReportConfig:
    """Options of ``report.html``. Kept out of ``PipelineConfig``: the report only presents what the
    stages wrote and never changes a result, so it does not belong in the rerunnable config."""

    max_points: int = 80_000
    """Points of the fused cloud drawn in the 3D view (an even stride over the PLY; 80 k draw
    smoothly in a browser and cost ~2.5 MB of HTML)."""
    max_faces: int = 60_000
    """Mesh triangles drawn (quadric decimation above this)."""
    thumb_width: int = 240
    """Width of each per-view thumbnail in pixels (height follows the photo)."""
    max_views: int = 60
    """Views given thumbnails (evenly spread over the scene when it has more)."""
    kept_depth_error: float = 0.01
    """A fused point marks a pixel of a view as kept when it lands within this relative depth of
    the view's depth map (fusion's own default ``max_depth_error``)."""
    frustum_scale: float = 0.08
    """Camera frusta drawn this deep, as a share of the scene's extent."""
    curve_points: int = 40
    """Tolerances sampled for the precision / recall curves (when ground truth is given)."""
    jpeg_quality: int = 85
    """Quality of the photo thumbnails (maps are PNG)."""
