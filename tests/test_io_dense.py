"""COLMAP dense .bin maps and point-cloud PLY files: byte layout and round trips."""

import numpy as np
import open3d as o3d
import pytest

from patchrecon.errors import PatchreconError
from patchrecon.io.colmap_dense import dense_map_name, read_colmap_array, write_colmap_array
from patchrecon.io.ply import PlyWriter, read_ply, write_ply


def test_bin_header_and_layout_are_byte_exact(tmp_path):
    h, w, c = 4, 5, 3
    arr = np.arange(h * w * c, dtype=np.float32).reshape(h, w, c)
    path = tmp_path / "n.bin"
    write_colmap_array(path, arr)
    raw = path.read_bytes()
    header = b"5&4&3&"
    assert raw[:len(header)] == header
    # one channel plane after another, each row by row, little-endian float32
    assert raw[len(header):] == np.ascontiguousarray(arr.transpose(2, 0, 1)).astype("<f4").tobytes()
    assert len(raw) == len(header) + 4 * h * w * c


def test_bin_round_trip_depth_and_normals(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3, (7, 9)).astype(np.float32)
    depth[2, 3] = 0
    normals = rng.normal(size=(7, 9, 3)).astype(np.float32)
    write_colmap_array(tmp_path / dense_map_name("a.jpg"), depth)
    write_colmap_array(tmp_path / "n.bin", normals)
    back = read_colmap_array(tmp_path / "a.jpg.geometric.bin")
    assert back.shape == (7, 9) and back.dtype == np.float32
    np.testing.assert_array_equal(back, depth)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "n.bin"), normals)


def test_bin_reads_a_hand_made_colmap_file(tmp_path):
    # What COLMAP writes for a 2x3 (w=2, h=3) depth map with values 1..6 row by row.
    (tmp_path / "d.bin").write_bytes(b"2&3&1&" + np.arange(1, 7, dtype="<f4").tobytes())
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "d.bin"), [[1, 2], [3, 4], [5, 6]])


def test_bin_truncated_or_garbage_is_a_user_error(tmp_path):
    (tmp_path / "t.bin").write_bytes(b"4&4&1&" + np.zeros(10, "<f4").tobytes())
    (tmp_path / "g.bin").write_bytes(b"hello world")
    for name in ("t.bin", "g.bin", "missing.bin"):
        with pytest.raises(PatchreconError, match=name):
            read_colmap_array(tmp_path / name)


def _cloud(n=50, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return xyz, nrm, rng.integers(0, 256, (n, 3))


def test_ply_round_trip_with_normals_and_colours(tmp_path):
    xyz, nrm, rgb = _cloud()
    write_ply(tmp_path / "c.ply", xyz, nrm, rgb)
    back = read_ply(tmp_path / "c.ply")
    np.testing.assert_allclose(back["xyz"], xyz, rtol=1e-6, atol=1e-6)  # float32 on disk
    np.testing.assert_allclose(back["normals"], nrm, atol=1e-6)
    np.testing.assert_array_equal(back["colors"], rgb)
    header = (tmp_path / "c.ply").read_bytes().split(b"end_header")[0].decode()
    props = [ln.split()[-1] for ln in header.splitlines() if ln.startswith("property")]
    assert props == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    assert "element vertex 50" in header and "binary_little_endian" in header


def test_ply_streaming_writer_and_open3d_interop(tmp_path):
    xyz, nrm, rgb = _cloud(30)
    with PlyWriter(tmp_path / "s.ply") as w:
        w.append(xyz[:10], nrm[:10], rgb[:10])
        w.append(xyz[10:], nrm[10:], rgb[10:])
    pcd = o3d.io.read_point_cloud(str(tmp_path / "s.ply"))
    np.testing.assert_allclose(np.asarray(pcd.points), xyz, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.normals), nrm, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.colors) * 255, rgb, atol=1e-3)
    o3d.io.write_point_cloud(str(tmp_path / "o.ply"), pcd)  # doubles, open3d's layout
    back = read_ply(tmp_path / "o.ply")
    np.testing.assert_allclose(back["xyz"], xyz, atol=1e-6)
    np.testing.assert_array_equal(back["colors"], rgb)
    o3d.io.write_point_cloud(str(tmp_path / "a.ply"), pcd, write_ascii=True)
    np.testing.assert_allclose(read_ply(tmp_path / "a.ply")["normals"], nrm, atol=1e-5)


def test_ply_failed_write_leaves_nothing(tmp_path):
    xyz, nrm, rgb = _cloud(5)
    with pytest.raises(RuntimeError):
        with PlyWriter(tmp_path / "x.ply") as w:
            w.append(xyz, nrm, rgb)
            raise RuntimeError("disk full")
    assert list(tmp_path.iterdir()) == []
    write_ply(tmp_path / "p.ply", xyz)
    back = read_ply(tmp_path / "p.ply")
    assert back["normals"] is None and back["colors"] is None and back["xyz"].shape == (5, 3)
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n"
                                       b"property float x\nend_header\n")
    with pytest.raises(PatchreconError, match="bad.ply"):
        read_ply(tmp_path / "bad.ply")


def test_ply_subsampled_read(tmp_path, monkeypatch):
    import patchrecon.io.ply as ply

    monkeypatch.setattr(ply, "CHUNK_BYTES", 27 * 64)  # many chunks of 64 vertices
    xyz, nrm, rgb = _cloud(1000)
    write_ply(tmp_path / "c.ply", xyz, nrm, rgb)
    sub = read_ply(tmp_path / "c.ply", max_points=100)
    keep = np.linspace(0, 999, 100).astype(int)
    assert sub["count"] == 1000 and sub["xyz"].shape == (100, 3)
    np.testing.assert_allclose(sub["xyz"], xyz[keep], atol=1e-6)
    np.testing.assert_array_equal(sub["colors"], rgb[keep])
    full = read_ply(tmp_path / "c.ply", max_points=5000)
    np.testing.assert_allclose(full["normals"], nrm, atol=1e-6)
