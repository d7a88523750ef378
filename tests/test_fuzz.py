"""Bad input, fuzzed (Hypothesis): every reader ends in PatchreconError or a usable result.

Readers: COLMAP models (binary and text), MVSNet cam.txt / pair.txt, PFM, PLY, checkpoints, YAML
configs, images (truncated, 16-bit, grey, RGBA, CMYK, EXIF-rotated, zero-size, huge claimed
dimensions, non-ASCII and space-containing names, symbolic links). Seeded (``derandomize``);
``PATCHRECON_FUZZ_EXAMPLES`` examples per test (25 in `make test`, more in `make fuzz`), and the
total run is printed at the end of the module.
"""

from __future__ import annotations

import dataclasses
import io
import os
import struct
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from patchrecon import config as cfg
from patchrecon.data.dataset import read_image
from patchrecon.errors import PatchreconError
from patchrecon.io import colmap, mvsnet
from patchrecon.io.pfm import read_pfm, write_pfm
from patchrecon.io.ply import read_ply, write_ply
from patchrecon.sfm.photos import collect_photos, probe_image

EXAMPLES = int(os.environ.get("PATCHRECON_FUZZ_EXAMPLES", "25"))
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large, HealthCheck.filter_too_much])
RUN: dict[str, int] = {}
"""Examples run per reader (printed by the module fixture)."""


def summary() -> str:
    """'fuzzed N examples: reader n, ...' (printed at the end of the session by tests/conftest.py)."""
    return f"fuzzed {sum(RUN.values())} examples: " + ", ".join(f"{k} {v}" for k, v in sorted(RUN.items()))


def _count(name: str) -> None:
    RUN[name] = RUN.get(name, 0) + 1


# -- byte mutations ---------------------------------------------------------------------------
@st.composite
def mutated(draw, data: bytes) -> bytes:
    """``data`` cut, with bytes flipped, inserted, deleted or a 4/8-byte count overwritten."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["cut", "flip", "insert", "delete", "u32", "u64"]))
        at = draw(st.integers(0, max(len(out) - 1, 0)))
        if op == "cut":
            del out[at:]
        elif op == "flip" and out:
            out[at] ^= draw(st.integers(1, 255))
        elif op == "insert":
            out[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del out[at:at + draw(st.integers(1, 16))]
        else:
            size = 4 if op == "u32" else 8
            value = draw(st.sampled_from([0, 1, 2, 7, 2**31 - 1, 2**32 - 1, 2**40, 2**63 - 1, 2**64 - 1]))
            out[at:at + size] = (value % 2 ** (8 * size)).to_bytes(size, "little")
    return bytes(out)


@st.composite
def mutated_text(draw, text: str) -> str:
    """``text`` with tokens replaced by odd ones, lines dropped / duplicated, or cut."""
    lines = text.splitlines()
    odd = st.sampled_from(["nan", "inf", "-1", "0", "1e309", "x", "", "999999999999", "3.5", "é", "#",
                           "PINHOLE", "-0", "1 2 3"])
    for _ in range(draw(st.integers(1, 5))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["token", "drop", "dup", "cut", "junk"]))
        words = lines[i].split(" ")
        if op == "token":
            words[draw(st.integers(0, len(words) - 1))] = draw(odd)
            lines[i] = " ".join(words)
        elif op == "drop":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "cut":
            lines = lines[:i] + [lines[i][:draw(st.integers(0, len(lines[i])))]]
        else:
            lines[i] = draw(st.text(max_size=30))
    return "\n".join(lines) + draw(st.sampled_from(["\n", ""]))


def _either(fn, *args):
    """Call a reader: its result, or None for PatchreconError (anything else fails the test)."""
    try:
        return fn(*args)
    except PatchreconError as e:
        assert str(e) and "\n" not in str(e).strip(), repr(e)  # one line
        return None


# -- COLMAP models ----------------------------------------------------------------------------
def _model() -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    for cid, model, params in ((1, "PINHOLE", [90, 90, 50, 40]), (2, "SIMPLE_RADIAL", [80, 50, 40, 0.01])):
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=100, height=80, params=params,
                                                        camera_id=cid))
    for iid in (1, 2, 3):
        im = pycolmap.Image(name=f"img {iid}.png", camera_id=1 + iid % 2, image_id=iid,
                            points2D=pycolmap.Point2DList([pycolmap.Point2D(np.array([10.0 * iid, 20.0]))]))
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([iid, 0.0, 0])))
    track = pycolmap.Track()
    for iid in (1, 2):
        track.add_element(iid, 0)
    rec.add_point3D(np.array([0.0, 0.0, 5.0]), track, np.array([200, 10, 30], np.uint8))
    return rec


@pytest.fixture(scope="module")
def model_files(tmp_path_factory) -> dict[str, dict[str, bytes]]:
    out = {}
    for kind in ("bin", "txt"):
        d = tmp_path_factory.mktemp(f"model_{kind}")
        _model().write_binary(d) if kind == "bin" else _model().write_text(d)
        out[kind] = {p.name: p.read_bytes() for p in d.iterdir()}
    return out


def _write_model(d: Path, files: dict[str, bytes]) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for old in d.iterdir():
        old.unlink()
    for name, data in files.items():
        (d / name).write_bytes(data)
    return d


def test_valid_models_read(model_files, tmp_path):
    for kind, files in model_files.items():
        rec = colmap.read_model(_write_model(tmp_path / kind, files))
        assert (rec.num_images(), rec.num_cameras(), rec.num_points3D()) == (3, 2, 1)


@FUZZ
@given(data=st.data())
def test_fuzz_colmap_binary_model(model_files, tmp_path, data):
    files = dict(model_files["bin"])
    name = data.draw(st.sampled_from(sorted(files)))
    files[name] = data.draw(mutated(files[name]))
    rec = _either(colmap.read_model, _write_model(tmp_path / "m", files))
    assert rec is None or isinstance(rec, pycolmap.Reconstruction)
    _count("colmap_binary")


@FUZZ
@given(data=st.data())
def test_fuzz_colmap_text_model(model_files, tmp_path, data):
    files = dict(model_files["txt"])
    name = data.draw(st.sampled_from(sorted(files)))
    files[name] = data.draw(mutated_text(files[name].decode())).encode("utf-8", "surrogatepass")
    rec = _either(colmap.read_model, _write_model(tmp_path / "m", files))
    assert rec is None or isinstance(rec, pycolmap.Reconstruction)
    _count("colmap_text")


# -- MVSNet cam.txt and pair.txt --------------------------------------------------------------
CAM = mvsnet.format_cam(np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]), np.eye(4)[:3], 2.0, 9.0)
PAIR = mvsnet.format_pair({0: ([1, 2], [3.5, 1.0]), 1: ([0], [3.5]), 2: ([], [])})


@FUZZ
@given(cam=mutated_text(CAM), pair=mutated_text(PAIR), fmt=st.sampled_from(["mvsnet", "patchmatchnet"]))
def test_fuzz_mvsnet_cam_and_pair(tmp_path, cam, pair, fmt):
    (tmp_path / "c.txt").write_text(cam, errors="surrogateescape")
    parsed = _either(mvsnet.read_cam, tmp_path / "c.txt")
    if parsed is not None:
        assert parsed.extrinsic.shape == (4, 4) and parsed.K.shape == (3, 3)
        rng = _either(mvsnet.cam_depth_range, parsed, fmt)
        assert rng is None or len(rng) == 2
    (tmp_path / "pair.txt").write_text(pair, errors="surrogateescape")
    pairs = _either(mvsnet.read_pair, tmp_path / "pair.txt")
    assert pairs is None or all(len(s) == len(w) for s, w in pairs.values())
    _count("mvsnet")


# -- PFM, PLY ---------------------------------------------------------------------------------
def _pfm_bytes(tmp: Path, shape) -> bytes:
    write_pfm(tmp / "x.pfm", np.arange(np.prod(shape), dtype=np.float32).reshape(shape))
    return (tmp / "x.pfm").read_bytes()


@FUZZ
@given(data=st.data(), shape=st.sampled_from([(3, 4), (2, 5, 3), (1, 1)]))
def test_fuzz_pfm(tmp_path, data, shape):
    raw = data.draw(mutated(_pfm_bytes(tmp_path, shape)))
    (tmp_path / "m.pfm").write_bytes(raw)
    img = _either(read_pfm, tmp_path / "m.pfm")
    assert img is None or (img.dtype == np.float32 and img.ndim in (2, 3))
    _count("pfm")


def _ply_bytes(tmp: Path, ascii_: bool) -> bytes:
    g = np.random.default_rng(0)
    xyz, nrm, col = g.random((6, 3)), g.random((6, 3)), g.integers(0, 255, (6, 3))
    if not ascii_:
        write_ply(tmp / "x.ply", xyz, nrm, col)
        return (tmp / "x.ply").read_bytes()
    rows = "\n".join(" ".join(f"{v:g}" for v in r) for r in np.hstack([xyz, col]))
    return ("ply\nformat ascii 1.0\nelement vertex 6\nproperty float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 0\n"
            f"property list uchar int vertex_indices\nend_header\n{rows}\n").encode()


@FUZZ
@given(data=st.data(), ascii_=st.booleans(), max_points=st.sampled_from([None, 2, 100]))
def test_fuzz_ply(tmp_path, data, ascii_, max_points):
    raw = _ply_bytes(tmp_path, ascii_)
    raw = data.draw(mutated_text(raw.decode())).encode("utf-8", "surrogatepass") if ascii_ \
        else data.draw(mutated(raw))
    (tmp_path / "m.ply").write_bytes(raw)
    cloud = _either(read_ply, tmp_path / "m.ply", max_points)
    if cloud is not None:
        n = len(cloud["xyz"])
        assert cloud["xyz"].shape == (n, 3) and (cloud["colors"] is None or cloud["colors"].shape == (n, 3))
    _count("ply")


# -- checkpoints ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory) -> bytes:
    from patchrecon.models.registry import build_model, save_checkpoint

    conf = cfg.ModelConfig(feature_channels=(8, 4, 4), num_depths=(4, 4, 2), reg_channels=4)
    path = save_checkpoint(tmp_path_factory.mktemp("ck") / "c.pt", build_model(conf), conf, 1)
    return path.read_bytes()


_LEAF = st.one_of(st.none(), st.booleans(), st.integers(-5, 2**40), st.floats(allow_nan=True),
                  st.text(max_size=8), st.lists(st.integers(-2, 64), max_size=4))


@FUZZ
@given(data=st.data(), how=st.sampled_from(["bytes", "dict"]))
def test_fuzz_checkpoints(tmp_path, checkpoint_bytes, data, how):
    from patchrecon.models.registry import load_checkpoint

    path = tmp_path / "m.pt"
    if how == "bytes":
        path.write_bytes(data.draw(mutated(checkpoint_bytes)))
    else:
        model_conf = data.draw(st.dictionaries(st.sampled_from(
            ["backbone", "feature_channels", "num_depths", "reg_channels", "channels_last", "nope"]), _LEAF,
            max_size=4))
        ckpt = {"kind": data.draw(st.sampled_from(["patchrecon-checkpoint", "other"])),
                "model": data.draw(st.sampled_from([{}, {"w": torch.zeros(2)}, "x"])),
                "model_conf": model_conf}
        torch.save(ckpt, path)
    got = _either(load_checkpoint, path)
    assert got is None or isinstance(got[0], torch.nn.Module)
    _count("checkpoint")


# -- YAML configs -----------------------------------------------------------------------------
CONFIG = yaml.safe_dump(cfg.to_dict(cfg.preset("fast")), sort_keys=False)
_YAML_ODD = st.sampled_from(["", "~", "[]", "{}", "[1, 2]", "yes", "-3", "1e400", ".nan", "'x'",
                             "!!binary aGk=", "2024-02-30", "{a: 1}", "&a [*a]", "\t", ": :", "- - -", "0x1F",
                             "[a, [b, [c]]]"])


def _check_types(conf) -> None:
    """Every field of a loaded config has the type of its default."""
    for f in dataclasses.fields(conf):
        value, default = getattr(conf, f.name), getattr(type(conf)(), f.name)
        if dataclasses.is_dataclass(default):
            _check_types(value)
        else:
            assert isinstance(value, type(default)), (f.name, value)


@FUZZ
@given(data=st.data())
def test_fuzz_yaml_config(tmp_path, data):
    lines = CONFIG.splitlines()
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(lines) - 1))
        key, sep, _ = lines[i].partition(":")
        odd = data.draw(st.one_of(_YAML_ODD, st.text(max_size=12)))
        lines[i] = f"{key}{sep} {odd}" if sep and data.draw(st.booleans()) else odd
    path = tmp_path / "c.yaml"
    path.write_text("\n".join(lines), errors="surrogateescape")
    conf = _either(cfg.load_yaml, path)
    if conf is not None:
        _check_types(conf)
    _count("yaml")


# -- images -----------------------------------------------------------------------------------
KINDS = ["png", "png16", "grey", "rgba", "cmyk", "exif", "tiff_float", "bmp", "jpg"]
NAMES = st.sampled_from(["a.png", "with space.png", "ñandú photo.jpg", "日本語.png", "x y z.tif", "ü.bmp"])


def _image_bytes(kind: str, w: int, h: int, seed: int) -> tuple[str, bytes]:
    """(extension, file bytes) of a small image of ``kind``."""
    rgb = (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)
    buf = io.BytesIO()
    if kind in ("cmyk", "exif", "jpg"):
        img = Image.fromarray(rgb).convert("CMYK") if kind == "cmyk" else Image.fromarray(rgb)
        exif = img.getexif()
        if kind == "exif":
            exif[0x0112] = 6  # rotate 90° on display
        img.save(buf, "JPEG", exif=exif)
        return ".jpg", buf.getvalue()
    if kind == "tiff_float":
        ok, enc = cv2.imencode(".tif", rgb.astype(np.float32) / 255)
        return ".tif", enc.tobytes()
    arr = {"png": rgb, "png16": rgb.astype(np.uint16) * 257, "grey": rgb[..., 0],
           "rgba": np.dstack([rgb, rgb[..., :1]]), "bmp": rgb}[kind]
    ext = ".bmp" if kind == "bmp" else ".png"
    ok, enc = cv2.imencode(ext, arr)
    return ext, enc.tobytes()


def _huge_png(w: int, h: int) -> bytes:
    import zlib

    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


@FUZZ
@given(kind=st.sampled_from(KINDS), w=st.integers(1, 40), h=st.integers(1, 30), seed=st.integers(0, 9),
       damage=st.sampled_from(["none", "cut", "zero", "huge", "mutate"]), name=NAMES, link=st.booleans(),
       data=st.data())
def test_fuzz_images(tmp_path, kind, w, h, seed, damage, name, link, data):
    tmp_path = Path(tempfile.mkdtemp(dir=tmp_path))  # (one folder per example)
    ext, raw = _image_bytes(kind, w, h, seed)
    if damage == "cut":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    elif damage == "zero":
        raw = b""
    elif damage == "huge":
        ext, raw = ".png", _huge_png(data.draw(st.sampled_from([40000, 2**31 - 1, 0])), 70000)
    elif damage == "mutate":
        raw = data.draw(mutated(raw))
    path = tmp_path / (Path(name).stem + ext)
    path.write_bytes(raw)
    if link:
        (tmp_path / "link").mkdir()
        path = (tmp_path / "link" / path.name)
        path.symlink_to(tmp_path / (Path(name).stem + ext))
    size, why = probe_image(path)
    assert (size is None) == bool(why)
    img = _either(read_image, path)
    if img is not None:
        assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.float32
        assert np.isfinite(img).all() and img.min() >= 0 and img.max() <= 1
    if damage == "none":
        assert size == (w, h) and img is not None and img.shape[:2] == (h, w)  # EXIF orientation not applied
    if damage in ("zero", "huge"):
        assert size is None
    _count("image")


def test_photo_folder_with_bad_files_skips_them_with_a_warning_naming_them(tmp_path, caplog):
    folder = tmp_path / "fotos mit Ümlaut"
    folder.mkdir()
    for i, kind in enumerate(["png", "exif", "png16", "grey"]):
        ext, raw = _image_bytes(kind, 32, 24, i)
        (folder / f"good {i}{ext}").write_bytes(raw)
    ext, raw = _image_bytes("jpg", 32, 24, 9)
    (folder / "cut.jpg").write_bytes(raw[: len(raw) // 2])
    (folder / "empty.png").write_bytes(b"")
    (folder / "huge.png").write_bytes(_huge_png(60000, 60000))
    (folder / "text.tif").write_text("not an image")
    (folder / "gone.jpg").symlink_to(tmp_path / "missing.jpg")
    (folder / "alias.png").symlink_to(folder / "good 0.png")
    photos = collect_photos(folder)
    assert photos.names == ["alias.png", "good 0.png", "good 1.jpg", "good 2.png", "good 3.png"]
    assert set(photos.skipped) == {"cut.jpg", "empty.png", "huge.png", "text.tif", "gone.jpg"}
    assert photos.skipped["gone.jpg"] == "broken symbolic link"
    assert "60000x60000" in photos.skipped["huge.png"]
    warning = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warning) == 1 and all(n in warning[0] for n in photos.skipped)
