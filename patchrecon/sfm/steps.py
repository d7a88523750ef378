"""The pycolmap steps of SfM: extraction, matching, mapping, triangulation, undistortion (CPU only).

Each step is one function taking paths and the stage config. pycolmap's own log goes to
``OUT/logs/pycolmap.*`` (glog); only ``--verbose`` echoes it to the terminal.
"""

from __future__ import annotations

import logging
from pathlib import Path

import pycolmap

from ..config import SfMConfig
from ..errors import PatchreconError
from ..io.colmap import largest_model
from ..log import logger
from .photos import PhotoSet
from .progress import StageProgress

SPATIAL_MIN_GPS_SHARE = 0.5
"""'auto' matching picks the spatial matcher for large sets where at least this share has GPS."""
KNOWN_PAIR_SELECTIONS = ("frustum", "matcher")
"""``SfMConfig.known_pair_selection`` values (pairs.py; the pycolmap matcher's own pairs)."""
KNOWN_MATCHINGS = ("epipolar", "pycolmap")
"""``SfMConfig.known_matching`` values (epipolar.py's matcher; pycolmap's match + RANSAC)."""


def redirect_pycolmap_log(logs_dir: Path) -> None:
    """Send pycolmap's glog output to ``logs_dir/pycolmap.<date>.<pid>``; terminal only if verbose."""
    logs_dir.mkdir(parents=True, exist_ok=True)
    verbose = logger.isEnabledFor(logging.DEBUG)
    pycolmap.logging.set_log_destination(pycolmap.logging.Level.INFO, str(logs_dir / "pycolmap."))
    pycolmap.logging.alsologtostderr = verbose
    pycolmap.logging.logtostderr = False
    pycolmap.logging.stderrthreshold = 0 if verbose else 3  # 3: FATAL only


def check_config(conf: SfMConfig) -> None:
    """Unknown matcher, mapper or camera model names fail before any work (one line each)."""
    _choice("matcher", conf.matcher, ["auto", *MATCHERS])
    _choice("mapper", conf.mapper, list(MAPPERS))
    _choice("known-camera pair selection", conf.known_pair_selection, list(KNOWN_PAIR_SELECTIONS))
    _choice("known-camera matching", conf.known_matching, list(KNOWN_MATCHINGS))
    models = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
    _choice("camera model", conf.camera_model, models)


def _choice(what: str, value: str, choices: list[str]) -> None:
    if value not in choices:
        raise PatchreconError(f"unknown {what} '{value}' (choose from {', '.join(choices)})")


# -- extraction -------------------------------------------------------------------------------------
def extraction_options(conf: SfMConfig, known: bool, longest_side: int) -> pycolmap.FeatureExtractionOptions:
    """SIFT on the CPU for photos up to ``longest_side``; the known-camera path is denser (``known_*``)."""
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = conf.num_threads
    opts.use_gpu = False
    opts.max_image_size = conf.max_image_size if conf.max_image_size > 0 else -1
    opts.sift.max_num_features = conf.max_num_features
    opts.sift.first_octave = first_octave(conf, known, longest_side)
    if known:
        opts.sift.peak_threshold = conf.known_peak_threshold
    return opts


def first_octave(conf: SfMConfig, known: bool, longest_side: int) -> int:
    """The configured first octave, but no upsampling (0) for photos larger than ``upsample_max_size``.

    Example:
        >>> first_octave(SfMConfig(), False, 640), first_octave(SfMConfig(), False, 3072)
        (-1, 0)
    """
    octave = conf.known_first_octave if known else conf.first_octave
    size = min(longest_side, conf.max_image_size) if conf.max_image_size > 0 else longest_side
    return max(octave, 0) if size > conf.upsample_max_size else octave


def extract(db: Path, photos: PhotoSet, conf: SfMConfig, progress: StageProgress,
            known: bool = False) -> None:
    """SIFT features of every photo into ``db``, numbered in name order.

    pycolmap numbers the images (and their cameras) in the order its extraction threads finish, and
    the matching and triangulation follow those numbers: with two photos per call the same photos gave
    1672 or 1685 points (a synthetic scene of 30 views with known cameras), and a depth stage that
    differed by 0.019 in F@2. So the photos are extracted together (all threads, one call per first
    octave) into a staging database, which is then copied into ``db`` in name order and renamed into
    place: ``db`` exists only complete. An interrupted extraction resumes from the staging database
    (pycolmap skips the photos already in it); a complete ``db`` is kept as it is.
    """
    if db.exists():
        logger.info(f"features: {db.name} is complete from an earlier try of this run, kept")
        return
    staging = db.with_name("extracted.db")
    single = conf.single_camera and not known
    if single and len(set(photos.sizes.values())) > 1:
        raise PatchreconError("--single-camera needs photos of one size; these have "
                              + ", ".join(f"{w}x{h}" for w, h in sorted(set(photos.sizes.values()))))
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = conf.camera_model
    mode = pycolmap.CameraMode.SINGLE if single else pycolmap.CameraMode.PER_IMAGE
    with progress.task("extracting features", total=len(photos)) as advance:
        for names in _by_first_octave(photos, conf, known):
            opts = extraction_options(conf, known, max(photos.sizes[names[0]]))
            pycolmap.extract_features(staging, photos.root, image_names=names, camera_mode=mode,
                                      reader_options=reader, extraction_options=opts,
                                      device=pycolmap.Device.cpu)
            advance(len(names))
    part = db.with_name(db.name + ".part")
    part.unlink(missing_ok=True)
    copy_in_name_order(staging, part)
    part.replace(db)
    staging.unlink()
    _check_extracted(db, photos)


def _by_first_octave(photos: PhotoSet, conf: SfMConfig, known: bool) -> list[list[str]]:
    """The photos' names, in name order, grouped by the first octave their size gets (one call each)."""
    groups: dict[int, list[str]] = {}
    for name in photos.names:
        groups.setdefault(first_octave(conf, known, max(photos.sizes[name])), []).append(name)
    return list(groups.values())


def copy_in_name_order(src: Path, dst: Path) -> None:
    """Copy an extraction database ``src`` into a new ``dst``: images numbered by name, each camera
    (and its one-camera rig) numbered by its first image, frames, keypoints, descriptors and pose
    priors carried over to the new numbers."""
    with pycolmap.Database.open(src) as s, pycolmap.Database.open(dst) as d:
        cameras = {c.camera_id: c for c in s.read_all_cameras()}
        priors = {p.corr_data_id.id: p for p in s.read_all_pose_priors()}
        new_camera: dict[int, int] = {}
        new_rig: dict[int, int] = {}
        for im in sorted(s.read_all_images(), key=lambda im: im.name):
            if im.camera_id not in new_camera:
                new_camera[im.camera_id] = d.write_camera(cameras[im.camera_id])
                rig = pycolmap.Rig()
                rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, new_camera[im.camera_id]))
                new_rig[im.camera_id] = d.write_rig(rig)
            image_id = d.write_image(pycolmap.Image(name=im.name, camera_id=new_camera[im.camera_id]))
            sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, new_camera[im.camera_id])
            frame = pycolmap.Frame()
            frame.rig_id = new_rig[im.camera_id]
            frame.add_data_id(pycolmap.data_t(sensor, image_id))
            d.write_frame(frame)
            d.write_keypoints(image_id, s.read_keypoints(im.image_id))
            d.write_descriptors(image_id, s.read_descriptors(im.image_id))
            if im.image_id in priors:
                prior = priors[im.image_id]
                prior.corr_data_id = pycolmap.data_t(sensor, image_id)
                d.write_pose_prior(prior)


def _check_extracted(db: Path, photos: PhotoSet) -> None:
    with pycolmap.Database.open(db) as d:
        done = {im.name for im in d.read_all_images() if d.num_keypoints_for_image(im.image_id) > 0}
    missing = [n for n in photos.names if n not in done]
    if missing:
        logger.warning(f"no features in {len(missing)} photo(s): {', '.join(missing[:5])}")


# -- matching ---------------------------------------------------------------------------------------
def choose_matcher(conf: SfMConfig, num_images: int, num_gps: int) -> str:
    """'auto' → exhaustive up to ``exhaustive_max_images``, then spatial with GPS, else sequential.

    Example:
        >>> choose_matcher(SfMConfig(), 30, 0), choose_matcher(SfMConfig(), 500, 400)
        ('exhaustive', 'spatial')
    """
    if conf.matcher != "auto":
        _choice("matcher", conf.matcher, ["auto", *MATCHERS])
        return conf.matcher
    if num_images <= conf.exhaustive_max_images:
        return "exhaustive"
    return "spatial" if num_gps >= SPATIAL_MIN_GPS_SHARE * num_images else "sequential"


def _sequential(db: Path, mopts, conf: SfMConfig) -> None:
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = conf.sequential_overlap
    pycolmap.match_sequential(db, matching_options=mopts, pairing_options=pairing,
                              verification_options=verification_options(conf), device=pycolmap.Device.cpu)


def _exhaustive(db: Path, mopts, conf: SfMConfig) -> None:
    pycolmap.match_exhaustive(db, matching_options=mopts, verification_options=verification_options(conf),
                              device=pycolmap.Device.cpu)


def _spatial(db: Path, mopts, conf: SfMConfig) -> None:
    pycolmap.match_spatial(db, matching_options=mopts, verification_options=verification_options(conf),
                           device=pycolmap.Device.cpu)


MATCHERS = {"exhaustive": _exhaustive, "sequential": _sequential, "spatial": _spatial}


def verification_options(conf: SfMConfig) -> pycolmap.TwoViewGeometryOptions:
    """The two-view verification of the matches, its RANSAC seeded with ``conf.seed``: unseeded (pycolmap's
    -1), two runs of templeSR's photos kept different inliers and registered 1237 or 1238 points."""
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.random_seed = conf.seed
    return opts


def _matching_options(conf: SfMConfig, guided: bool) -> pycolmap.FeatureMatchingOptions:
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = conf.num_threads
    mopts.use_gpu = False
    mopts.guided_matching = guided
    return mopts


def match(db: Path, conf: SfMConfig, progress: StageProgress, guided: bool = False) -> str:
    """Match and verify features in ``db``; returns the matcher used."""
    with pycolmap.Database.open(db) as d:
        num_images, num_gps = d.num_images(), d.num_pose_priors()
    name = choose_matcher(conf, num_images, num_gps)
    with progress.task(f"matching features ({name})"):
        MATCHERS[name](db, _matching_options(conf, guided), conf)
    return name


def matcher_pairs(db: Path, conf: SfMConfig) -> tuple[list[tuple[int, int]], str]:
    """The image-id pairs the configured pycolmap matcher (``choose_matcher``) would match, and its name."""
    with pycolmap.Database.open(db) as d:
        name = choose_matcher(conf, d.num_images(), d.num_pose_priors())
        generator = PAIR_GENERATORS[name](_pairing_options(name, conf), d)
        return [(int(a), int(b)) for a, b in generator.all_pairs()], name


def _pairing_options(name: str, conf: SfMConfig):
    if name == "sequential":
        opts = pycolmap.SequentialPairingOptions()
        opts.overlap = conf.sequential_overlap
        return opts
    return pycolmap.ExhaustivePairingOptions() if name == "exhaustive" else pycolmap.SpatialPairingOptions()


PAIR_GENERATORS = {"exhaustive": pycolmap.ExhaustivePairGenerator,
                   "sequential": pycolmap.SequentialPairGenerator, "spatial": pycolmap.SpatialPairGenerator}


def match_pairs(db: Path, pairs: list[tuple[str, str]], conf: SfMConfig, progress: StageProgress,
                guided: bool, label: str) -> None:
    """pycolmap matching and RANSAC verification (then guided re-matching) of the named image pairs only."""
    pairs_file = db.with_name("pairs.txt")
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    popts = pycolmap.ImportedPairingOptions()
    popts.match_list_path = pairs_file
    with progress.task(f"matching features ({label})"):
        pycolmap.match_image_pairs(db, matching_options=_matching_options(conf, guided),
                                   pairing_options=popts, verification_options=verification_options(conf),
                                   device=pycolmap.Device.cpu)


# -- mapping ----------------------------------------------------------------------------------------
def _incremental(db: Path, photos: PhotoSet, out_dir: Path, conf: SfMConfig,
                 progress: StageProgress) -> dict:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = 1  # (repeatable: with 2 threads the same matches gave one of two models)
    opts.random_seed = conf.seed
    opts.image_names = photos.names
    with progress.task("registering images (incremental)", total=len(photos)) as advance:
        return pycolmap.incremental_mapping(db, photos.root, out_dir, options=opts,
                                            initial_image_pair_callback=lambda: advance(2),
                                            next_image_callback=lambda: advance(1))


def _global(db: Path, photos: PhotoSet, out_dir: Path, conf: SfMConfig, progress: StageProgress) -> dict:
    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = conf.num_threads
    opts.random_seed = conf.seed
    opts.image_names = photos.names
    opts.mapper.global_positioning.use_gpu = False
    opts.mapper.bundle_adjustment.ceres.use_gpu = False
    with progress.task("global mapping (rotation averaging, positioning, bundle adjustment)"):
        return pycolmap.global_mapping(db, photos.root, out_dir, options=opts)


MAPPERS = {"incremental": _incremental, "global": _global}


def map_images(db: Path, photos: PhotoSet, out_dir: Path, conf: SfMConfig,
               progress: StageProgress) -> pycolmap.Reconstruction | None:
    """Poses and points from the matched ``db``; the largest model, or None when none was built."""
    _choice("mapper", conf.mapper, list(MAPPERS))
    out_dir.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(conf.seed)
    return largest_model(MAPPERS[conf.mapper](db, photos, out_dir, conf, progress))


def triangulate(rec: pycolmap.Reconstruction, db: Path, photos: PhotoSet, out_dir: Path,
                conf: SfMConfig, progress: StageProgress) -> pycolmap.Reconstruction:
    """Points from the matches of ``db`` with the poses and intrinsics of ``rec`` held fixed."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = conf.num_threads
    opts.random_seed = conf.seed
    out_dir.mkdir(parents=True, exist_ok=True)
    with progress.task("triangulating points (known cameras)"):
        return pycolmap.triangulate_points(rec, db, photos.root, out_dir, options=opts,
                                           refine_intrinsics=False)


def undistort(model_dir: Path, photos: PhotoSet, names: list[str], out_dir: Path, conf: SfMConfig,
              progress: StageProgress) -> None:
    """Undistort the registered photos ``names`` to PINHOLE into ``out_dir/{images,sparse,stereo}``."""
    uopts = pycolmap.UndistortCameraOptions()
    uopts.max_image_size = conf.max_image_size if conf.max_image_size > 0 else -1
    with progress.task("undistorting images"):
        pycolmap.undistort_images(out_dir, model_dir, photos.root, image_names=names,
                                  output_type="COLMAP", undistort_options=uopts, num_threads=conf.num_threads)
