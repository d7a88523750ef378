"""Planar completion and sky removal (patchrecon.planes): the plane fit, the regions, and the pass on
a synthetic scene whose blank surfaces carry noise instead of depth."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from patchrecon import planes
from patchrecon.config import FusionConfig, PlanesConfig
from patchrecon.errors import PatchreconError
from patchrecon.io.pfm import read_pfm, write_pfm
from patchrecon.scene import Scene
from patchrecon.workspace import Workspace


def test_fit_plane_recovers_inverse_depth_plane_among_outliers():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 1, 4000), rng.uniform(0, 0.75, 4000)
    q = 0.002 * x - 0.001 * y + 0.0015  # 1/d of a plane: affine in the pixel coordinates
    wrong = rng.random(4000) < 0.7  # 70 % outliers, as on a blank floor
    q_obs = np.where(wrong, q * rng.uniform(0.7, 1.3, 4000), q)
    plane, inliers = planes.fit_plane(x, y, q_obs, PlanesConfig(), rng)
    assert np.allclose(plane, [0.002, -0.001, 0.0015], rtol=1e-3, atol=1e-7)
    assert inliers[~wrong].mean() == 1.0
    assert inliers[wrong].mean() < 0.1


def test_a_textured_region_whose_support_fits_no_plane_falls_back_to_its_edge_band():
    """A region the photo shows texture on (not blank) whose confirmed pixels inside are scattered
    guesses (no plane explains a quarter of them) and whose edge band lies on the true plane: with
    ``textured_support`` 'all' it gets no plane; with 'band_fallback' the plane comes from the band,
    fills the unconfirmed pixels and leaves the confirmed ones as they are; an unknown rule is refused."""
    h, w = 60, 80
    x, y = np.meshgrid(np.arange(w) / w, np.arange(h) / w)
    truth = 1.0 / (0.002 * x + 0.001 * y + 0.001)
    rng = np.random.default_rng(3)
    labels = np.zeros((h, w), np.int32)
    labels[1:-1, 1:-1] = 1
    support = truth.astype(np.float32).copy()
    inner = np.zeros((h, w), bool)
    inner[4:-4, 4:-4] = True
    support[inner] = (truth * rng.uniform(0.5, 1.5, (h, w)))[inner]  # scattered, fusion-confirmed guesses
    support[~inner & (labels > 0)] = 0
    support[::2, ::2][inner[::2, ::2]] = 0  # unconfirmed pixels inside
    target = (labels > 0) & (support == 0)
    grey = 128 + rng.normal(0, 3, (h, w))  # texture: not blank
    depth = np.where(support > 0, support, truth * 0.5).astype(np.float32)
    for fallback in (False, True):
        support_rule = "band_fallback" if fallback else "all"
        conf = PlanesConfig(skip_top=False, min_spread=0.1, textured_support=support_rule, band_std=np.inf)
        assert not planes.blank_regions(grey, labels, conf.blank_std)[1]
        out, filled = planes.plane_fill(depth, support, labels, conf, np.random.default_rng(0), (1.0, 1e4),
                                        grey=grey)
        if not fallback:
            assert not filled.any() and np.array_equal(out, depth)
            continue
        assert filled[target].all() and not filled[support > 0].any()
        assert np.abs(out[target] / truth[target] - 1).max() < 1e-3
        assert np.array_equal(out[support > 0], depth[support > 0])
    with pytest.raises(PatchreconError, match="textured_support 'edges'"):
        planes.plane_fill(depth, support, labels, PlanesConfig(skip_top=False, textured_support="edges"),
                          np.random.default_rng(0), (1.0, 1e4), grey=grey)


def _floor() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A 60×80 view's one region (all but a 1-px border): its true depth (a plane), another plane's
    depth, the labels, and the pixels more than 4 px inside (where fusion confirms guesses)."""
    h, w = 60, 80
    x, y = np.meshgrid(np.arange(w) / w, np.arange(h) / w)
    labels = np.zeros((h, w), np.int32)
    labels[1:-1, 1:-1] = 1
    inner = np.zeros((h, w), bool)
    inner[4:-4, 4:-4] = True
    return 1.0 / (0.002 * x + 0.001 * y + 0.001), 1.0 / (0.001 * x + 0.003 * y + 0.0012), labels, inner


def _guessed_support(truth: np.ndarray, inside: np.ndarray, labels: np.ndarray, inner: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(support, target, depth) of ``_floor``'s region: the border band confirmed on the truth, 3 of 4
    inner pixels confirmed at ``inside``, the rest unconfirmed (target) with a wrong network depth."""
    support = truth.astype(np.float32).copy()
    support[inner] = inside[inner]
    support[~inner & (labels > 0)] = 0
    support[::2, ::2][inner[::2, ::2]] = 0
    target = (labels > 0) & (support == 0)
    return support, target, np.where(support > 0, support, truth * 0.5).astype(np.float32)


def test_band_checked_takes_the_edge_band_s_plane_only_where_the_region_s_own_support_holds_it():
    """Textured regions, their edge band on the true plane. A floor whose confirmed pixels inside are
    30 % on the truth, 45 % on a consistent wrong plane, the rest scattered: 'all' takes the wrong
    plane, 'band' and 'band_checked' the truth. A region whose confirmed pixels inside all lie off the
    band's plane (a curved surface seen as another plane): 'band' still takes the band's plane,
    'band_checked' refuses it (it explains under ``min_inliers`` of the region) and takes the inside's."""
    truth, other, labels, inner = _floor()
    rng = np.random.default_rng(4)
    h, w = labels.shape
    grey = 128 + rng.normal(0, 3, (h, w))
    draw = rng.random((h, w))
    floor = np.where(draw < 0.3, truth, np.where(draw < 0.75, other, truth * rng.uniform(0.6, 1.4, (h, w))))
    for inside, want in ((floor, {"all": other, "band": truth, "band_checked": truth}),
                         (other, {"all": other, "band": truth, "band_checked": other})):
        support, target, depth = _guessed_support(truth, inside, labels, inner)
        for rule, plane in want.items():
            conf = PlanesConfig(skip_top=False, min_spread=0.1, textured_support=rule, band_std=np.inf)
            rng0 = np.random.default_rng(0)
            out, filled = planes.plane_fill(depth, support, labels, conf, rng0, (1.0, 1e4), grey=grey)
            assert filled[target].all(), rule
            assert np.median(np.abs(out[target] / plane[target] - 1)) < 1e-3, rule
        # a region whose photo is textured beyond band_std (this one's spread ~3) keeps the plane of all
        conf = PlanesConfig(skip_top=False, min_spread=0.1, textured_support="band_checked", band_std=0.6)
        out, _ = planes.plane_fill(depth, support, labels, conf, rng0, (1.0, 1e4), grey=grey)
        assert np.median(np.abs(out[target] / other[target] - 1)) < 1e-3


def test_a_surface_as_noisy_as_hard_s_is_blank_and_takes_its_edge_band_s_plane():
    """hard's surfaces: sensor noise gives the 1-px-blurred photo a spread of ~0.5 (above the old
    ``blank_std`` 0.35). The confirmed pixels inside are the network's consistent guesses (60 % on a
    wrong plane, 10 % on the truth), the edge band is on the truth. At the default ``blank_std`` the
    region is blank: its plane comes from the band and replaces the guesses inside; at 0.35 it was
    faint, the band's plane explained too few of its pixels, and the guesses' plane was taken."""
    truth, other, labels, inner = _floor()
    rng = np.random.default_rng(5)
    h, w = labels.shape
    grey = cv2.GaussianBlur((200 + rng.normal(0, 2.1, (h, w))).astype(np.float32), (0, 0), 1.0)
    spread = planes.region_spread(grey, labels)[1]
    assert 0.45 < spread < 0.5 < PlanesConfig().blank_std  # hard's surfaces: 0.46–0.51
    draw = rng.random((h, w))
    guesses = np.where(draw < 0.1, truth, np.where(draw < 0.7, other, truth * rng.uniform(0.6, 1.4, (h, w))))
    support, target, depth = _guessed_support(truth, guesses, labels, inner)
    wrong_inside = inner & (support > 0) & (np.abs(support / truth - 1) > 0.01)
    for blank_std, plane in ((PlanesConfig().blank_std, truth), (0.35, other)):
        conf = PlanesConfig(skip_top=False, min_spread=0.1, blank_std=blank_std)
        out, filled = planes.plane_fill(depth, support, labels, conf, np.random.default_rng(0), (1.0, 1e4),
                                        grey=grey)
        assert filled[target].all(), blank_std
        assert np.median(np.abs(out[target] / plane[target] - 1)) < 1e-3, blank_std
    assert np.median(np.abs(out[wrong_inside] / support[wrong_inside] - 1)) < 1e-6  # faint: guesses kept
    conf = PlanesConfig(skip_top=False, min_spread=0.1)
    out, _ = planes.plane_fill(depth, support, labels, conf, np.random.default_rng(0), (1.0, 1e4), grey=grey)
    assert np.median(np.abs(out[wrong_inside] / truth[wrong_inside] - 1)) < 1e-3  # blank: replaced


def test_regions_split_blank_areas_at_edges_and_drop_texture():
    rgb = np.full((60, 80, 3), 200, np.uint8)
    rgb[:, 40:] = 120  # two blank halves, one edge between them
    rgb[:20, :20] = np.random.default_rng(1).integers(0, 255, (20, 20, 3))  # texture
    labels = planes.regions(rgb, PlanesConfig())
    left, right = labels[40, 10], labels[40, 70]
    assert left > 0 and right > 0 and left != right
    assert (labels[:20, :20] > 0).mean() < 0.2
    assert (labels[:, 39:41] == 0).all()  # the edge belongs to no region


def test_plane_fill_completes_a_region_from_its_edge_support():
    h, w = 60, 80
    x, y = np.meshgrid(np.arange(w) / w, np.arange(h) / w)
    truth = 1.0 / (0.002 * x + 0.001 * y + 0.001)
    labels = np.ones((h, w), np.int32)
    support = np.zeros((h, w), np.float32)
    support[:5], support[-5:] = truth[:5], truth[-5:]  # confirmed only along two edges
    noisy = (truth * np.random.default_rng(2).uniform(0.8, 1.2, (h, w))).astype(np.float32)
    conf = PlanesConfig(skip_top=False, min_spread=0.1, support_reach=-1)  # no edge: the image's border
    out, filled = planes.plane_fill(noisy, support, labels, conf, np.random.default_rng(0), (1.0, 1e4))
    assert filled.sum() == h * w - 10 * w
    assert np.abs(out[filled] / truth[filled] - 1).max() < 1e-3
    # a region touching the top row is left alone (the sky)
    out2, filled2 = planes.plane_fill(noisy, support, labels, PlanesConfig(), np.random.default_rng(0),
                                      (1.0, 1e4))
    assert not filled2.any() and np.array_equal(out2, noisy)


def test_plane_support_is_the_edge_band_not_the_guesses_deep_inside():
    """A blank region whose edges carry the true plane and whose interior carries a consistent wrong
    plane (the network's guesses, confirmed by fusion) on many more pixels: the plane comes from the
    edge band (and replaces the guesses), unless the support reaches everywhere or the photo shows
    texture there."""
    h, w = 60, 80
    x, y = np.meshgrid(np.arange(w) / w, np.arange(h) / w)
    truth = 1.0 / (0.002 * x + 0.001 * y + 0.001)
    guess = 1.0 / (0.001 * x + 0.003 * y + 0.0012)
    labels = np.zeros((h, w), np.int32)
    labels[1:-1, 1:-1] = 1  # the region; its 1-px frame is the edge
    support = truth.astype(np.float32).copy()
    inner = np.zeros((h, w), bool)
    inner[8:-8, 8:-8] = True
    support[inner] = guess[inner]
    support[~inner & (labels > 0)] = 0  # unconfirmed between the edge and the guesses
    support[::3, ::3][inner[::3, ::3]] = 0  # some unconfirmed pixels inside to fill
    assert inner.sum() > 4 * ((support > 0) & ~inner).sum()
    target = (labels > 0) & (support == 0)
    for reach, want in ((-1, guess), (2, truth)):
        conf = PlanesConfig(skip_top=False, min_spread=0.1, support_reach=reach)
        depth = np.where(support > 0, support, truth * 0.5)  # the confirmed pixels hold their depth
        out, filled = planes.plane_fill(depth, support, labels, conf, np.random.default_rng(0), (1.0, 1e4))
        assert filled[target].all()
        assert np.abs(out[target] / want[target] - 1).max() < 1e-3, reach
    # on the edge band's plane (reach 2), the confirmed guesses deep inside are replaced too where they
    # are off it by more than deep_tolerance (the two planes cross: near the crossing they are not),
    # also those the plane's own inlier tolerance would count as on it
    err = np.abs(guess / truth - 1)
    off = inner & (err > conf.deep_tolerance)
    near = off & (err < conf.tolerance)
    assert conf.deep_tolerance < conf.tolerance and near.sum() > 20
    assert filled[off].all() and off.sum() > 0.95 * inner.sum()
    assert np.abs(out[labels > 0] / truth[labels > 0] - 1).max() < conf.deep_tolerance
    # a region whose photo has texture (spread 3 grey levels) is not blank: every confirmed pixel
    # supports its plane, as the network saw something there, and none is replaced
    grey = 150 + np.random.default_rng(3).normal(0, 3, (h, w))
    out, filled = planes.plane_fill(depth, support, labels, conf, np.random.default_rng(0), (1.0, 1e4), grey)
    assert np.abs(out[target] / guess[target] - 1).max() < 1e-3 and not filled[(support > 0)].any()
    flat = np.full((h, w), 150.0)
    out, _ = planes.plane_fill(depth, support, labels, conf, np.random.default_rng(0), (1.0, 1e4), flat)
    assert np.abs(out[labels > 0] / truth[labels > 0] - 1).max() < conf.tolerance


@pytest.fixture(scope="module")
def blank_scene(tmp_path_factory):
    """A weak synthetic scene whose depth maps are exact on textured pixels and on edges, ±20 % noise
    on the weakly textured pixels away from edges (what the network does there), a far guess in the
    sky."""
    from patchrecon import sfm, views
    from patchrecon.config import SfMConfig, ViewsConfig
    from patchrecon.synthetic import generate

    root = tmp_path_factory.mktemp("planes")
    src = generate("weak", root / "scene", seed=3, num_views=6, width=160, height=120)
    ws = Workspace(root / "ws")
    sfm.main(SfMConfig(), src / "images", ws.root, sparse=src / "gt_colmap")
    views.main(ViewsConfig(), ws.root)
    scene = Scene.from_json(ws.scene_json)
    rng = np.random.default_rng(4)

    for v in scene.views:
        gt = read_pfm(src / "gt_depth" / f"{v.stem}.pfm")
        weak = cv2.imread(str(src / "weak_masks" / f"{v.stem}.png"), cv2.IMREAD_GRAYSCALE) > 127
        grey = cv2.GaussianBlur(cv2.imread(str(src / "images" / v.name), cv2.IMREAD_GRAYSCALE), (0, 0), 1.0)
        edge_free = cv2.distanceTransform((cv2.Canny(grey, 8, 24) == 0).astype(np.uint8), cv2.DIST_L2, 3)
        weak &= edge_free > 3  # the network is right on the photo's edges (shading, shadows), not between
        d = np.where(weak, gt * rng.uniform(0.8, 1.2, gt.shape), gt).astype(np.float32)
        d[gt <= 0] = v.depth_max * 0.98  # sky: a consistent far guess
        write_pfm(ws.depth_path(v.stem), d)
        write_pfm(ws.conf_path(v.stem), np.ones_like(d))
    return src, ws, scene


def _weak_within_1pc(ws, src, scene) -> float:

    good = total = 0
    for v in scene.views:
        d, gt = read_pfm(ws.depth_path(v.stem)), read_pfm(src / "gt_depth" / f"{v.stem}.pfm")
        m = (cv2.imread(str(src / "weak_masks" / f"{v.stem}.png"), cv2.IMREAD_GRAYSCALE) > 127) & (gt > 0)
        good += int((np.abs(d[m] / gt[m] - 1) < 0.01).sum())
        total += int(m.sum())
    return good / total


def test_pass_completes_blank_surfaces_and_is_undone_when_off(blank_scene):
    src, ws, scene = blank_scene
    raw = {v.stem: read_pfm(ws.depth_path(v.stem)).copy() for v in scene.views}
    before = _weak_within_1pc(ws, src, scene)
    counts = planes.main(PlanesConfig(), ws, FusionConfig())
    after = _weak_within_1pc(ws, src, scene)
    assert counts["views"] == len(scene.views) and counts["filled_share"] > 0.2
    assert after > before + 0.3, (before, after)  # measured 0.35 → 0.87
    for v in scene.views:  # the network's maps are kept, bit for bit
        assert np.array_equal(read_pfm(planes.NetworkMaps(ws.root).depth_path(v.stem)), raw[v.stem])
    record = json.loads((ws.depth / planes.RECORD).read_text())
    assert record["counts"]["views"] == len(scene.views)
    assert not (ws.depth / planes.FILLS).exists()  # step 1's maps are gone with the pass
    assert not (ws.depth / planes.FINISHED).exists()  # and the finished ones
    # a second call finds its record and writes nothing
    stamp = ws.depth_path(scene.views[0].stem).stat().st_mtime_ns
    planes.main(PlanesConfig(), ws, FusionConfig())
    assert ws.depth_path(scene.views[0].stem).stat().st_mtime_ns == stamp
    # switched off: the network's maps are back
    planes.main(PlanesConfig(enabled=False), ws, FusionConfig())
    for v in scene.views:
        assert np.array_equal(read_pfm(ws.depth_path(v.stem)), raw[v.stem])
    assert not (ws.depth / planes.RECORD).exists()


def test_pass_reruns_for_maps_the_depth_stage_rewrote(blank_scene):
    src, ws, scene = blank_scene
    planes.main(PlanesConfig(), ws, FusionConfig())
    stem = scene.views[1].stem
    fresh = read_pfm(planes.NetworkMaps(ws.root).depth_path(stem)) * 1.001  # the depth stage again
    planes.forget_network_maps(ws, stem)
    write_pfm(ws.depth_path(stem), fresh)
    planes.main(PlanesConfig(), ws, FusionConfig())
    assert np.array_equal(read_pfm(planes.NetworkMaps(ws.root).depth_path(stem)), fresh)
    assert not np.array_equal(read_pfm(ws.depth_path(stem)), fresh)  # completed again


def test_the_pass_on_threads_gives_the_maps_of_one_thread(blank_scene, monkeypatch):
    """Its views are worked two at a time (``utils.per_view``): the maps are those of one thread,
    bit for bit, with the refinement and the refit on."""
    import patchrecon.utils
    from patchrecon.config import RefineConfig

    src, ws, scene = blank_scene
    maps = {}
    for cores in (1, 2):
        monkeypatch.setattr(patchrecon.utils.os, "cpu_count", lambda cores=cores: cores)
        planes.main(PlanesConfig(), ws, FusionConfig(), overwrite=True, refine=RefineConfig(enabled=True))
        maps[cores] = {v.stem: read_pfm(ws.depth_path(v.stem)) for v in scene.views}
    assert any((m > 0).any() for m in maps[1].values())
    for stem, depth in maps[1].items():
        assert np.array_equal(depth, maps[2][stem]), stem


def _pair(at_infinity: bool, baseline: float = 0.5, period: float = 9.0):
    """Two views ``baseline`` apart (view 1 also turned by 3 degrees) of a smooth texture f (``period``
    px along x in view 0), either at infinity
    (a backdrop: view 1 sees it through the rotation only) or on the plane z = 5 (view 0's frame)."""
    from patchrecon.fusion.store import MapStore
    from patchrecon.scene import View

    class Store(MapStore):
        def __init__(self, scene, imgs, depths):  # maps in memory, no workspace behind them
            super().__init__(Workspace(Path("unused")), scene)
            self._imgs, self._depths = imgs, depths

        def depth(self, i):
            return self._depths[i]

        def colors(self, i):
            return self._imgs[i].reshape(-1, 3)

    h, w = 60, 80
    K = np.array([[80.0, 0, 40], [0, 80, 30], [0, 0, 1]])
    a = np.deg2rad(3)
    R1 = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t1 = -R1 @ np.array([baseline, 0, 0])
    views = [View("a.png", w, h, K, np.hstack([np.eye(3), np.zeros((3, 1))]), 1.0, 100.0),
             View("b.png", w, h, K, np.hstack([R1, t1[:, None]]), 1.0, 100.0)]

    def f(u, v):  # grey levels of the texture at view 0's pixel (u, v)
        return 120 + 50 * np.sin(u / period) + 40 * np.cos(v / 7.0)

    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R1  # view 1's rays, world frame
    if at_infinity:
        p = rays @ K.T
    else:
        centre = np.array([baseline, 0, 0])
        X = centre + rays * ((5.0 - centre[2]) / rays[..., 2])[..., None]
        p = X @ K.T
    img1 = f(p[..., 0] / p[..., 2], p[..., 1] / p[..., 2])
    imgs = [np.repeat(g[..., None], 3, 2).astype(np.uint8) for g in (f(u, v), img1)]
    depths = [np.full((h, w), 5.0, np.float32)] * 2
    return Store(Scene(views), imgs, depths), depths[0]


@pytest.mark.parametrize("at_infinity", [True, False])
def test_sky_test_separates_infinity_from_a_surface(at_infinity):
    store, depth = _pair(at_infinity)
    labels = np.ones(depth.shape, np.int32)
    found = planes.sky_labels(store, 0, [1], labels, depth, PlanesConfig())
    assert found == ([1] if at_infinity else [])


def test_an_interrupted_pass_reruns_to_the_uninterrupted_maps(blank_scene, monkeypatch):
    src, ws, scene = blank_scene
    planes.main(PlanesConfig(), ws, FusionConfig(), overwrite=True)
    done = {v.stem: read_pfm(ws.depth_path(v.stem)).copy() for v in scene.views}
    real, calls = planes.finish_view, []

    def dies_at_the_third(*args, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(planes, "finish_view", dies_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        planes.main(PlanesConfig(tolerance=0.02), ws, FusionConfig())  # other settings: a new pass
    assert not (ws.depth / planes.RECORD).exists()
    assert not (ws.depth / planes.FILLS).exists()  # step 1's maps do not outlive the pass
    monkeypatch.setattr(planes, "finish_view", real)
    planes.main(PlanesConfig(), ws, FusionConfig())
    for v in scene.views:
        assert np.array_equal(read_pfm(ws.depth_path(v.stem)), done[v.stem])


def test_refinement_alone_runs_in_the_pass(blank_scene):
    from patchrecon.config import RefineConfig

    src, ws, scene = blank_scene
    counts = planes.main(PlanesConfig(enabled=False), ws, FusionConfig(), refine=RefineConfig(enabled=True))
    assert counts["filled_share"] == 0 and counts["refined_share"] > 0.01
    assert planes.NetworkMaps(ws.root).depth_path(scene.views[0].stem).exists()
    planes.main(PlanesConfig(enabled=False), ws, FusionConfig(), refine=RefineConfig(enabled=False))
    assert not planes.NetworkMaps(ws.root).depth_path(scene.views[0].stem).exists()  # put back


def _step1(ws, scene):
    from patchrecon.fusion import plan_views
    from patchrecon.fusion.store import MapStore

    conf, fusion = PlanesConfig(), FusionConfig()
    store = MapStore(planes.NetworkMaps(ws.root), scene, capacity=fusion.num_sources + 2)
    plan, _ = plan_views(scene, store, fusion)
    fills = planes.FillStore()
    for i, sources in plan.items():
        fills.put(i, planes.fill_view(store, i, sources, fusion, conf))
    return store, plan, fills


def test_the_vote_gives_a_region_with_a_wrong_plane_the_plane_the_other_views_agree_on(blank_scene):
    from patchrecon.plane_vote import agreement, vote

    src, ws, scene = blank_scene
    planes.main(PlanesConfig(), ws, FusionConfig(), overwrite=True)  # the network's maps kept aside
    store, plan, fills = _step1(ws, scene)
    f = fills.get(0)
    r = max((r for r in f.planes if f.blank[r]), key=lambda r: (f.labels == r).sum())  # the floor
    region, right = f.labels == r, f.planes[r]
    wrong = right * 1.15  # 13 % nearer: a plane through the wrong support
    fills.put(0, planes.revoted(store, 0, f, {r: wrong}, PlanesConfig()))
    idx = np.flatnonzero(region.ravel())[::7]
    own = agreement(scene, fills.depth, 0, region.shape, idx, wrong, plan[0], 0.01)
    true = agreement(scene, fills.depth, 0, region.shape, idx, right, plan[0], 0.01)
    assert own < 0.05 and true > 0.4, (own, true)
    chosen = vote(fills, scene, plan, PlanesConfig(), FusionConfig())
    assert r in chosen.get(0, {})
    x, y = planes.pixel_grid(region.shape)
    q_new = chosen[0][r][0] * x[region] + chosen[0][r][1] * y[region] + chosen[0][r][2]
    q_right = right[0] * x[region] + right[1] * y[region] + right[2]
    assert np.median(np.abs(q_new / q_right - 1)) < 0.005
    fixed = planes.revoted(store, 0, fills.get(0), chosen[0], PlanesConfig())
    gt = read_pfm(src / "gt_depth" / f"{scene.views[0].stem}.pfm")
    m = region & fixed.filled & (gt > 0)
    err = np.abs(fixed.depth[m] / gt[m] - 1)  # the wrong plane's fill was 13 % off
    assert np.median(err) < 0.001 and (err < 0.01).mean() > 0.75, (np.median(err), (err < 0.01).mean())
    assert vote(fills, scene, plan, PlanesConfig(vote_min=1.01), FusionConfig()) == {}


def test_the_refit_rests_the_blank_planes_on_the_finished_edge_bands(blank_scene):
    """Finished maps exact on the edge bands (what the refinement mends) with every blank region's
    pixels 2 % too far (a first plane on a fattened band): the refit brings the blank regions back
    to the truth and leaves every other pixel as it was finished."""
    src, ws, scene = blank_scene
    planes.main(PlanesConfig(), ws, FusionConfig(), overwrite=True)  # the network's maps kept aside
    store, plan, fills = _step1(ws, scene)
    finished, blank_px = planes.ArrayStore(), {}
    for i in plan:
        f, gt = fills.get(i), read_pfm(src / "gt_depth" / f"{scene.views[i].stem}.pfm")
        blank_px[i] = f.blank[f.labels] & (f.labels > 0)
        depth = np.where(blank_px[i], gt * 1.02, gt).astype(np.float32)
        finished.put_arrays(i, {"depth": depth, "confidence": np.ones_like(depth)})
    maps = planes.FinishedMaps(store, finished)
    out = {i: (d, c, n) for i, d, c, n in planes.refitted(maps, plan, FusionConfig(), PlanesConfig(),
                                                             planes.FillStore(), {i: {} for i in plan})}
    errors, refit, blank_gt = [], 0, 0
    for i, (depth, _, counts) in out.items():
        gt, before = read_pfm(src / "gt_depth" / f"{scene.views[i].stem}.pfm"), maps.depth(i)
        assert np.array_equal(depth[~blank_px[i]], before[~blank_px[i]])  # nothing else moves
        m = blank_px[i] & (gt > 0) & (depth != before)
        errors.append(np.abs(depth[m] / gt[m] - 1))
        refit, blank_gt = refit + counts["refit"], blank_gt + int((blank_px[i] & (gt > 0)).sum())
    err = np.concatenate(errors)
    moved = len(err) / blank_gt
    assert refit == len(err) and moved > 0.9, (refit, len(err), moved)  # measured 0.98
    # measured: median 0.07 %, 0.92 within 0.5 % (all were 2 % off)
    assert np.median(err) < 0.002 and (err < 0.005).mean() > 0.8, (np.median(err), (err < 0.005).mean())


@pytest.mark.parametrize("blank_only", [False, True])
def test_step1_tests_only_the_regions_bands_and_fills_as_the_whole_view_does(blank_scene, monkeypatch,
                                                                              blank_only):
    """Step 1 asks fusion only about the regions (the refit's, ``blank_only``: the blank ones) and
    their bands, the only support it reads: its fills are those of the support tested on every pixel."""
    from patchrecon.fusion import plan_views
    from patchrecon.fusion.store import MapStore

    src, ws, scene = blank_scene
    planes.main(PlanesConfig(), ws, FusionConfig(), overwrite=True)  # the network's maps kept aside
    conf, fusion = PlanesConfig(), FusionConfig()
    store = MapStore(planes.NetworkMaps(ws.root), scene, capacity=fusion.num_sources + 2)
    plan, _ = plan_views(scene, store, fusion)
    parts = {i: planes.fill_view(store, i, s, fusion, conf, blank_only) for i, s in plan.items()}
    tested = {i: planes.region_bands(f.labels, f.blank if blank_only else np.ones(len(f.blank), bool))
              for i, f in parts.items()}
    monkeypatch.setattr(planes, "region_bands", lambda labels, which: np.ones(labels.shape, bool))
    for i, s in plan.items():
        whole, part = planes.fill_view(store, i, s, fusion, conf, blank_only), parts[i]
        assert np.array_equal(whole.depth, part.depth) and np.array_equal(whole.filled, part.filled)
        assert whole.planes.keys() == part.planes.keys() and all(
            np.array_equal(whole.planes[r], part.planes[r]) for r in whole.planes)
        assert np.array_equal(part.support, np.where(tested[i], whole.support, 0))
        assert (whole.support[~tested[i]] > 0).any()  # confirmed there, but never read
    shares = [m.mean() for m in tested.values()]
    assert 0.05 < np.mean(shares) < 0.95, shares


def test_region_medians_are_scipys_numbers_on_every_path():
    """The packed-key sort gives ``scipy.ndimage.median``'s medians bit for bit (odd and even counts,
    ties, negative values, ≤ 16-bit integers), and other inputs take scipy's own path."""
    from scipy import ndimage

    from patchrecon.planes import region_medians

    rng = np.random.default_rng(3)
    labels = rng.integers(0, 40, (60, 80)).astype(np.int32)
    labels[labels == 7] = 0  # a gap in the ids
    labels[0, 0] = 41  # a one-pixel region
    ids = np.unique(labels[labels > 0])
    values = {
        "float32": rng.normal(0, 3, labels.shape).astype(np.float32),
        "ties": rng.integers(-3, 4, labels.shape).astype(np.float32),
        "uint8": rng.integers(0, 256, labels.shape).astype(np.uint8),
        "int16": rng.integers(-900, 900, labels.shape).astype(np.int16),
        "float64": rng.normal(0, 3, labels.shape),
    }
    nan = values["float32"].copy()
    nan[5, 5] = np.nan
    values["nan"] = nan
    for name, v in values.items():
        got_ids, got = region_medians(v, labels)
        assert np.array_equal(got_ids, ids), name
        want = np.asarray(ndimage.median(v, labels, ids), np.float64)
        assert np.array_equal(got, want, equal_nan=True), name
    assert [len(x) for x in region_medians(values["float32"], np.zeros_like(labels))] == [0, 0]
