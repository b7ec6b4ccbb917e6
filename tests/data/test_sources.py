"""Sources and safe readers: npz pairs, 3DMatch metadata (both layouts), .pth without torch, KITTI, bad input."""

from __future__ import annotations

import os
import pickle
import sys

import numpy as np
import pytest

from gmonet_jax.data import io as dio
from gmonet_jax.data import sources as S
from gmonet_jax.data.labels import overlap_ratio
from gmonet_jax.geometry import make_transform, random_rotation


def _write_legacy_pth(path, obj):
    """A legacy (non-zip) torch.save file by hand: magic, protocol, sys_info, object, storage keys."""
    with open(path, "wb") as f:
        pickle.dump(0x1950A86A20F9469CFC6C, f, protocol=2)
        pickle.dump(1001, f, protocol=2)
        pickle.dump({"protocol_version": 1001, "little_endian": True,
                     "type_sizes": {"short": 2, "int": 4, "long": 4}}, f, protocol=2)
        pickle.dump(obj, f, protocol=2)
        pickle.dump([], f, protocol=2)


class _Evil:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def test_real_npz_pairs_overlap_matches(real_3dmatch):
    src = S.NpzPairSource(real_3dmatch)
    assert len(src) == 24
    for i in range(len(src)):
        p = src[i]
        assert p.src.dtype == np.float32 and p.ref.shape[1] == 3
        assert p.transform.shape == (4, 4)
        ov = overlap_ratio(p.src, p.ref, p.transform, 0.0375)
        assert abs(ov - p.meta["overlap"]) < 0.02, (src.files[i], ov, p.meta["overlap"])
        # inverse transform is a negative control: much lower overlap
        assert overlap_ratio(p.src, p.ref, np.linalg.inv(p.transform), 0.0375) < ov
    lo = S.NpzPairSource(real_3dmatch, benchmark="3DLoMatch")
    assert 0 < len(lo) < 24
    assert all("3DLoMatch" in lo[i].meta["benchmark"] for i in range(len(lo)))


def test_both_metadata_layouts_parse_and_agree(shared_data):
    meta = shared_data / "3dmatch" / "metadata"
    if not meta.is_dir():
        pytest.skip("3dmatch metadata absent")
    for bm, n in (("3DMatch", 1623), ("3DLoMatch", 1781)):
        geo = S.load_3dmatch_metadata(meta / "geotransformer" / f"{bm}.pkl")
        pred = S.load_3dmatch_metadata(meta / "predator" / f"{bm}.pkl")
        assert len(geo) == len(pred) == n
        key = lambda r: (r["scene"], r["ref_id"], r["src_id"])
        gd = {key(r): r for r in geo}
        assert {key(r) for r in pred} == set(gd)
        for r in pred[:200]:
            assert np.abs(gd[key(r)]["transform"] - r["transform"]).max() < 1e-6
        # benchmark gt.log agrees with the pickles (SOURCES.md: <= 5e-4)
        scenes = S.read_benchmark(meta / "benchmarks", bm)
        assert sum(len(s.pairs) for s in scenes.values()) == n
        for r in geo[:100]:
            t = scenes[r["scene"]].transforms[(r["ref_id"], r["src_id"])]
            assert np.abs(t - r["transform"]).max() < 5e-4
    assert sum(len(s.non_consecutive()) for s in S.read_benchmark(meta / "benchmarks", "3DMatch").values()) == 1279
    val = S.load_3dmatch_metadata(meta / "geotransformer" / "val.pkl")
    assert len(val) == 1331


def test_benchmark_scene_readers(shared_data):
    d = shared_data / "3dmatch" / "metadata" / "benchmarks" / "3DMatch" / "7-scenes-redkitchen"
    if not d.is_dir():
        pytest.skip("benchmark folder absent")
    sc = S.read_benchmark_scene(d)
    assert sc.num_fragments == 60 and sc.pairs[0] == (0, 1)
    assert sc.infos[(0, 1)].shape == (6, 6) and np.allclose(sc.infos[(0, 1)], sc.infos[(0, 1)].T)
    assert sc.overlaps[(0, 1)] == pytest.approx(0.8017)
    assert np.allclose(sc.transforms[(0, 1)][3], [0, 0, 0, 1])


def test_pth_read_without_torch_and_3dmatch_source(tmp_path, real_3dmatch):
    assert "torch" not in sys.modules
    pair = S.NpzPairSource(real_3dmatch)[0]
    root = tmp_path / "3DMatch"
    scene = root / "data" / "test" / pair.meta["scene"]
    scene.mkdir(parents=True)
    _write_legacy_pth(scene / f"cloud_bin_{pair.meta['ref_id']}.pth", pair.ref.astype(np.float64))
    np.save(scene / f"cloud_bin_{pair.meta['src_id']}.npy", pair.src)  # .npy fallback for the missing .pth
    pth = dio.load_pth(scene / f"cloud_bin_{pair.meta['ref_id']}.pth")
    assert pth.dtype == np.float64 and np.array_equal(pth.astype(np.float32), pair.ref)
    (root / "metadata").mkdir()
    r = pair.transform
    # Predator layout (dict of lists) for the test benchmark
    with open(root / "metadata" / "3DMatch.pkl", "wb") as f:
        pickle.dump({"src": [f"test/{pair.meta['scene']}/cloud_bin_{pair.meta['src_id']}.pth"],
                     "tgt": [f"test/{pair.meta['scene']}/cloud_bin_{pair.meta['ref_id']}.pth"],
                     "rot": [r[:3, :3]], "trans": [r[:3, 3:4]], "overlap": [np.float64(0.8)]}, f)
    src = S.ThreeDMatchSource(root, split="test", benchmark="3DMatch")
    s = src[0]
    # a missing fragment names the file and the expected layout
    (scene / f"cloud_bin_{pair.meta['src_id']}.npy").rename(tmp_path / "moved.npy")
    with pytest.raises(FileNotFoundError, match=f"(?s)cloud_bin_{pair.meta['src_id']}.pth.*expected 3DMatch layout"):
        src[0]
    (tmp_path / "moved.npy").rename(scene / f"cloud_bin_{pair.meta['src_id']}.npy")
    assert len(src) == 1 and s.meta["ref_id"] == pair.meta["ref_id"] and s.meta["benchmark"] == "3DMatch"
    assert np.array_equal(s.ref, pair.ref) and np.array_equal(s.src, pair.src)
    assert np.allclose(s.transform, pair.transform)
    assert "torch" not in sys.modules


def test_restricted_unpickler_refuses_code(tmp_path):
    target = tmp_path / "pwned"
    bad = tmp_path / "evil.pkl"
    bad.write_bytes(pickle.dumps({"rot": [_Evil(target)]}))
    with pytest.raises(dio.UnsafePickleError, match="posix.system|os.system|nt.system"):
        dio.load_pickle(bad)
    assert not target.exists()
    bad_pth = tmp_path / "cloud_bin_0.pth"
    _write_legacy_pth(bad_pth, _Evil(target))
    with pytest.raises(dio.UnsafePickleError, match=str(bad_pth)):
        dio.load_points(bad_pth)
    assert not target.exists()
    # builtins like eval / getattr are refused too
    evil2 = tmp_path / "evil2.pkl"
    evil2.write_bytes(b"cbuiltins\neval\n(S'1+1'\ntR.")
    with pytest.raises(dio.UnsafePickleError, match="builtins.eval"):
        dio.load_pickle(evil2)


def test_bad_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="expected 3DMatch layout"):
        S.ThreeDMatchSource(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="metadata/"):
        S.ThreeDMatchSource(tmp_path, split="val")
    with pytest.raises(ValueError, match="unknown 3DMatch split 'tset'"):
        S.ThreeDMatchSource(tmp_path, split="tset")
    with pytest.raises(ValueError, match="unknown KITTI split"):
        S.KittiSource(tmp_path, split="training")
    with pytest.raises(FileNotFoundError, match="expected KITTI odometry layout"):
        S.KittiSource(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="missing.npy"):
        dio.load_points(tmp_path / "missing.npy")
    corrupt = tmp_path / "cloud_bin_3.pth"
    corrupt.write_bytes(b"\x80\x02garbage")
    with pytest.raises(ValueError, match="cloud_bin_3.pth"):
        dio.load_points(corrupt)
    npz = tmp_path / "scene__0__1.npz"
    npz.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="scene__0__1.npz"):
        S.NpzPairSource([npz])[0]
    # NaN rows are dropped with a warning; a non-rigid transform is rejected naming the pair file
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    pts[3] = np.nan
    good = tmp_path / "s__0__1.npz"
    np.savez(good, src=pts, ref=pts, transform=make_transform(random_rotation(rng), [0, 0, 1]))
    with pytest.warns(UserWarning, match="dropped 1 of 50"):
        assert len(S.NpzPairSource([good])[0].src) == 49
    bad_t = tmp_path / "s__0__2.npz"
    np.savez(bad_t, src=pts[4:], ref=pts[4:], transform=np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValueError, match=r"s__0__2.npz \(transform\).*orthonormal"):
        S.NpzPairSource([bad_t])[0]
    nan_t = tmp_path / "s__0__3.npz"
    np.savez(nan_t, src=pts[4:], ref=pts[4:], transform=np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="NaN or Inf"):
        S.NpzPairSource([nan_t])[0]
    pick = tmp_path / "s__0__4.npz"
    np.savez(pick, src=np.array([object()], dtype=object), ref=pts[4:], transform=np.eye(4))
    with pytest.raises(ValueError, match="s__0__4.npz"):
        S.NpzPairSource([pick])[0]


@pytest.mark.parametrize("suffix", [".xyzn", ".xyzrgb", ".pts", ".ply", ".pcd", ".xyz", ".npy"])
def test_load_points_reads_every_advertised_text_and_open3d_format(tmp_path, suffix):
    import open3d as o3d

    from gmonet_jax.data.io import load_points

    pts = np.random.default_rng(0).uniform(-2, 2, (50, 3)).round(3)
    path = tmp_path / f"cloud{suffix}"
    if suffix == ".npy":
        np.save(path, pts)
    elif suffix == ".xyz":
        np.savetxt(path, pts)
    else:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        cloud.normals = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, 1.0], (50, 1)))
        cloud.colors = o3d.utility.Vector3dVector(np.full((50, 3), 0.5))
        assert o3d.io.write_point_cloud(str(path), cloud)
    np.testing.assert_allclose(load_points(path, dtype=np.float64), pts, atol=1e-5)


def test_load_points_las(tmp_path):
    laspy = pytest.importorskip("laspy")
    from gmonet_jax.data.io import load_points

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets, header.scales = np.array([4.5e5, 5.4e6, 0.0]), np.array([0.001, 0.001, 0.001])
    las = laspy.LasData(header)
    pts = np.array([[450001.5, 5400002.25, 10.0], [450003.0, 5400001.0, 12.5]] * 10)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.write(str(tmp_path / "c.las"))
    np.testing.assert_allclose(load_points(tmp_path / "c.las", dtype=np.float64), pts, atol=1e-6)
    (tmp_path / "bad.las").write_text("not las")
    with pytest.raises(ValueError, match="bad.las: unreadable LAS"):
        load_points(tmp_path / "bad.las")


def test_rotated_source_turns_the_source_and_keeps_the_ground_truth_true():
    rng = np.random.default_rng(0)
    src = (rng.normal(size=(200, 3)) + [5.0, -2.0, 1.0]).astype(np.float32)
    t = make_transform(random_rotation(rng), rng.normal(size=3))
    ref = (src @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
    base = S.ListSource([S._sample(src, ref, t, "toy")] * 3)
    rot = S.RotatedSource(base, seed=7)
    angles = []
    for i in range(3):
        s = rot[i]
        moved = s.src.astype(np.float64) @ s.transform[:3, :3].T + s.transform[:3, 3]
        np.testing.assert_allclose(moved, ref, atol=1e-4)  # the new ground truth still maps src onto ref
        np.testing.assert_allclose(s.src.mean(0), src.mean(0), atol=1e-4)  # turned about its own centroid
        angles.append(np.degrees(np.arccos(np.clip((np.trace(rot.rotation(i)) - 1) / 2, -1, 1))))
        assert s.meta["rotation_seed"] == 7
    assert len(set(np.round(angles, 6))) == 3 and max(angles) > 20  # one rotation per pair
    np.testing.assert_array_equal(S.RotatedSource(base, seed=7)[1].src, rot[1].src)  # deterministic
    assert not np.allclose(S.RotatedSource(base, seed=8)[1].src, rot[1].src)
    small = S.RotatedSource(base, seed=7, max_deg=10)
    for i in range(3):
        r = small.rotation(i)
        assert np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))) <= 10 + 1e-6
    with pytest.raises(ValueError, match="max_deg"):
        S.RotatedSource(base, max_deg=0)
