"""`patchrecon view WORKSPACE`: a live 3D viewer in the browser, built on viser (nerfstudio's).

The scene: every camera as a frustum showing its photo, the fused cloud (or the SfM points), the
mesh when there is one, and one view's depth map as a point cloud, chosen with a slider (built
when first shown, then kept). viser is optional: ``pip install 'patchrecon[viewer]'``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import PatchreconError
from ..normals import backproject
from ..scene import scale_K
from .collect import Contents, ViewEntry, collect
from .config import ReportConfig
from .figures import scene_extent
from .thumbs import _read_image, _read_map, resize_to

INSTALL_VIEWER = "pip install 'patchrecon[viewer]' (or `make setup`)"


@dataclass
class ViewerConfig:
    """What the live viewer serves."""

    host: str = "127.0.0.1"
    """Interface to listen on (0.0.0.0 to reach it from another machine)."""
    port: int = 8080
    max_points: int = 400_000
    """Points of the fused cloud sent to the browser (an even stride above this)."""
    image_width: int = 320
    """Width of the photo shown inside each frustum."""
    depth_width: int = 240
    """Depth maps are resampled to this width before back-projection (points per view ~ w·h)."""
    frustum_scale: float = 0.06
    """Frustum depth as a share of the scene's extent."""
    point_size: float = 0.0
    """Point size in world units; 0 = 0.1 % of the scene's extent."""


def require_viser():
    """The viser module, or a one-line PatchreconError with the install command."""
    try:
        import viser
    except ImportError as e:
        raise PatchreconError(f"the live viewer needs viser: {INSTALL_VIEWER}") from e
    return viser


def rotation_wxyz(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) of a 3x3 rotation matrix.

    Example:
        >>> rotation_wxyz(np.diag([1.0, -1.0, -1.0])).round(6).tolist()
        [0.0, 1.0, 0.0, 0.0]
    """
    m = R
    w = np.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2
    x = np.copysign(x, m[2, 1] - m[1, 2])
    y = np.copysign(y, m[0, 2] - m[2, 0])
    z = np.copysign(z, m[1, 0] - m[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def depth_points(view: ViewEntry, depth: np.ndarray, photo: np.ndarray | None,
                 width: int) -> tuple[np.ndarray, np.ndarray]:
    """A view's depth map back-projected: (N, 3) world points, (N, 3) uint8 RGB colours."""
    h0, w0 = depth.shape
    w = min(width, w0)
    h = max(1, round(h0 * w / w0))
    d = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)  # no blend with invalid zeros
    K = scale_K(view.K, w / view.width, h / view.height)
    v, u = np.nonzero(d > 0)
    cam = backproject(d, K)[v, u].astype(np.float64)
    R, t = view.cam_from_world[:, :3], view.cam_from_world[:, 3]
    world = (cam - t) @ R
    if photo is None:
        return world, np.full((len(world), 3), 200, np.uint8)
    rgb = cv2.cvtColor(cv2.resize(photo, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    return world, rgb[v, u]


class Viewer:
    """A running viser server showing one workspace; ``handles`` maps scene names to handles."""

    def __init__(self, contents: Contents, conf: ViewerConfig) -> None:
        viser = require_viser()
        self.contents, self.conf = contents, conf
        self.server = viser.ViserServer(host=conf.host, port=conf.port, verbose=False)
        self.extent = scene_extent(contents)
        self.size = conf.point_size or 0.001 * self.extent
        self.handles: dict[str, object] = {}
        self._set_up()
        self._add_cameras()
        self._add_geometry()
        self._add_gui()

    @property
    def url(self) -> str:
        host = "localhost" if self.conf.host == "0.0.0.0" else self.conf.host
        return f"http://{host}:{self.server.get_port()}"

    def _set_up(self) -> None:
        """Up = the cameras' mean up; the first view from behind the cameras, looking at the cloud."""
        views, cam = self.contents.views, self.server.initial_camera
        cam.near, cam.far = 1e-3 * self.extent, 20 * self.extent
        if not views:
            return
        up = -np.mean([v.cam_from_world[1, :3] for v in views], axis=0)
        up = up / (np.linalg.norm(up) or 1.0)
        centres = np.array([v.center for v in views])
        cloud = self.contents.cloud
        target = np.median(cloud["xyz"], axis=0) if cloud is not None else centres.mean(axis=0)
        away = centres.mean(axis=0) - target
        away = away if np.linalg.norm(away) > 1e-6 * self.extent else 0.5 * self.extent * up
        self.server.scene.set_up_direction(tuple(up.tolist()))
        cam.up, cam.look_at = tuple(up.tolist()), tuple(target.tolist())
        cam.position = tuple((target + 1.6 * away + 0.3 * self.extent * up).tolist())

    def _add_cameras(self) -> None:
        for v in self.contents.views:
            photo = _read_image(v.image)
            image = None if photo is None else cv2.cvtColor(resize_to(photo, self.conf.image_width),
                                                             cv2.COLOR_BGR2RGB)
            fov = 2 * np.arctan2(v.height / 2, v.K[1, 1])
            self.handles[f"/cameras/{v.stem}"] = self.server.scene.add_camera_frustum(
                f"/cameras/{v.stem}", fov=float(fov), aspect=v.width / v.height,
                scale=self.conf.frustum_scale * self.extent, image=image, color=(255, 90, 80),
                wxyz=rotation_wxyz(v.cam_from_world[:, :3].T), position=v.center)

    def _add_geometry(self) -> None:
        c = self.contents
        if c.cloud is not None:
            colors = c.cloud["colors"]
            colors = np.full((len(c.cloud["xyz"]), 3), 160) if colors is None else colors
            self.handles["/cloud"] = self.server.scene.add_point_cloud(
                "/cloud", np.asarray(c.cloud["xyz"], np.float32), np.asarray(colors, np.uint8),
                point_size=self.size, precision="float32")
        if c.mesh is not None:
            self.handles["/mesh"] = self.server.scene.add_mesh_simple(
                "/mesh", np.asarray(c.mesh["vertices"], np.float32),
                np.asarray(c.mesh["faces"], np.uint32), color=(200, 200, 200), visible=c.cloud is None)

    def _add_gui(self) -> None:
        gui, c = self.server.gui, self.contents
        gui.add_markdown(f"**{c.root.name}**: {len(c.views)} cameras"
                         + (f", {c.cloud['label']} ({c.cloud['count']:,} points)" if c.cloud else ""))
        for name in ("/cloud", "/mesh"):
            if name in self.handles:
                box = gui.add_checkbox(f"show {name[1:]}", self.handles[name].visible)
                box.on_update(lambda _e, n=name, b=box: setattr(self.handles[n], "visible", b.value))
        with_depth = [i for i, v in enumerate(c.views) if v.depth is not None]
        if with_depth:
            self.slider = gui.add_slider("depth of view", 0, len(with_depth) - 1, 1, 0)
            self.slider.on_update(lambda _e: self.show_depth(with_depth[self.slider.value]))
            self.show_depth(with_depth[0])

    def show_depth(self, index: int) -> None:
        """Show view ``index``'s depth map as points (built on first use) and hide the others."""
        v = self.contents.views[index]
        name = f"/depth/{v.stem}"
        if name not in self.handles:
            depth = _read_map(v.depth)
            if depth is None:
                return
            pts, rgb = depth_points(v, depth, _read_image(v.image), self.conf.depth_width)
            self.handles[name] = self.server.scene.add_point_cloud(
                name, pts.astype(np.float32), rgb, point_size=1.5 * self.size, precision="float32")
        for key, h in self.handles.items():
            if key.startswith("/depth/"):
                h.visible = key == name

    def stop(self) -> None:
        self.server.stop()


def serve(ws: Path, conf: ViewerConfig | None = None) -> Viewer:
    """Start the viewer of workspace ``ws`` and return it (the server runs in its own threads)."""
    conf = conf or ViewerConfig()
    require_viser()
    contents = collect(ws, ReportConfig(max_points=conf.max_points))
    if not contents.views and contents.cloud is None:
        raise PatchreconError(f"{ws} has no cameras and no points to show yet "
                              "(run `patchrecon sfm` first)")
    return Viewer(contents, conf)


def wait_forever() -> None:
    """Block the main thread (the server runs in its own) until Ctrl-C."""
    while True:
        time.sleep(1.0)


def main(ws: Path, conf: ViewerConfig | None = None) -> None:
    """Serve ``ws`` until Ctrl-C."""
    from ..log import console

    viewer = serve(ws, conf)
    console.print(f"viewer of {Path(ws)} at [bold]{viewer.url}[/] (Ctrl-C stops it)")
    try:
        wait_forever()
    except KeyboardInterrupt:
        console.print("viewer stopped")
    finally:
        viewer.stop()
