"""KITTI: velodyne + poses + calib reproduce the stored transform; standard pairing; both layouts load."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from gmonet_jax.data import sources as S
from gmonet_jax.data.io import load_pickle
from gmonet_jax.geometry import relative_rotation_error


@pytest.fixture(scope="module")
def kitti(shared_data):
    d = shared_data / "kitti"
    if not (d / "seq05" / "velodyne").is_dir():
        pytest.skip("shared/data/kitti absent")
    return d


def _raw_root(tmp_path, kitti):
    """The standard odometry layout, built from the shared seq-05 files with symlinks."""
    seq = tmp_path / "sequences" / "05"
    (seq / "velodyne").mkdir(parents=True)
    for f in ("000540.bin", "001319.bin"):
        (seq / "velodyne" / f).symlink_to(kitti / "seq05" / "velodyne" / f)
    (seq / "calib.txt").symlink_to(kitti / "seq05" / "calib.txt")
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "05.txt").symlink_to(kitti / "seq05" / "poses.txt")
    return tmp_path


def test_velodyne_poses_calib_reproduce_stored_transform(kitti):
    stored = np.load(kitti / "pairs" / "seq05__000540__001319.npz")
    poses = S.read_kitti_poses(kitti / "seq05" / "poses.txt")
    tr = S.read_kitti_calib(kitti / "seq05" / "calib.txt")
    t = S.kitti_relative_transform(poses[540], poses[1319], tr)
    assert np.linalg.norm(t[:3, 3] - stored["transform"][:3, 3]) < 0.01
    assert relative_rotation_error(t[:3, :3], stored["transform"][:3, :3]) < 0.1
    # the stored clouds are the velodyne xyz of the .bin files
    from gmonet_jax.data.io import load_kitti_bin

    np.testing.assert_array_equal(load_kitti_bin(kitti / "seq05" / "velodyne" / "000540.bin"), stored["src"])


def test_standard_pairing_matches_geotransformer_metadata(kitti):
    poses = S.read_kitti_poses(kitti / "seq05" / "poses.txt")
    meta = [d for d in load_pickle(kitti / "metadata" / "geotransformer" / "train.pkl") if d["seq_id"] == 5]
    want = {(int(d["frame1"]), int(d["frame0"])) for d in meta}  # (src, ref)
    got = S.kitti_standard_pairs(poses)
    assert len(got) == len(want) == 209 and set(got) == want
    assert all(np.linalg.norm(poses[s, :3, 3] - poses[r + 1, :3, 3]) > 10 for s, r in got)


def test_kitti_raw_and_downsampled_sources(tmp_path, kitti):
    root = _raw_root(tmp_path / "raw", kitti)
    src = S.KittiSource(root, split="train", layout="raw", sequences=[5])
    assert len(src) == 209
    # the shared pair is not a standard pair (8.9 m apart); load it through the same code path
    poses = S.read_kitti_poses(root / "poses" / "05.txt")
    src.records = [dict(src.records[0], ref_id=1319, src_id=540,
                        ref_path=root / "sequences/05/velodyne/001319.bin",
                        src_path=root / "sequences/05/velodyne/000540.bin",
                        transform=S.kitti_relative_transform(poses[540], poses[1319],
                                                             S.read_kitti_calib(root / "sequences/05/calib.txt")))]
    s = src[0]
    assert s.meta["scene"] == "05" and s.meta["benchmark"] == "KITTI"
    assert 5000 < len(s.src) < 60000  # voxel-averaged at 0.3 m
    from gmonet_jax.data.labels import overlap_ratio

    assert abs(overlap_ratio(s.src, s.ref, s.transform, 0.3) - 0.486) < 0.05  # SOURCES.md: 0.486
    # downsampled layout: GeoTransformer metadata + npy
    ds = tmp_path / "ds"
    (ds / "downsampled" / "05").mkdir(parents=True)
    (ds / "metadata").mkdir()
    np.save(ds / "downsampled/05/001319.npy", s.ref)
    np.save(ds / "downsampled/05/000540.npy", s.src)
    with open(ds / "metadata" / "val.pkl", "wb") as f:
        pickle.dump([{"seq_id": 5, "frame0": np.int64(1319), "frame1": 540, "transform": s.transform,
                      "pcd0": "downsampled/05/001319.npy", "pcd1": "downsampled/05/000540.npy"}], f)
    d = S.KittiSource(ds, split="val")[0]
    np.testing.assert_array_equal(d.ref, s.ref)
    np.testing.assert_allclose(d.transform, s.transform)


def test_kitti_bad_input(tmp_path):
    bad = tmp_path / "000001.bin"
    bad.write_bytes(b"\x00" * 10)
    from gmonet_jax.data.io import load_kitti_bin

    with pytest.raises(ValueError, match="000001.bin"):
        load_kitti_bin(bad)
    (tmp_path / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(ValueError, match="no 'Tr:'"):
        S.read_kitti_calib(tmp_path / "calib.txt")
    (tmp_path / "poses.txt").write_text("1 0 0\n")
    with pytest.raises(ValueError, match="12 pose values"):
        S.read_kitti_poses(tmp_path / "poses.txt")


def test_kitti_make_batch_with_calibrated_limits(kitti):
    from gmonet_jax.config import get_config
    from gmonet_jax.data.batch import PairSample
    from gmonet_jax.data.loader import make_batch
    from gmonet_jax.data.pyramid import budget_ladder, calibrate_neighbor_limits, grid_subsample

    z = np.load(kitti / "pairs" / "seq05__000540__001319.npz")
    src, ref = grid_subsample(z["src"], 0.3), grid_subsample(z["ref"], 0.3)
    cfg = get_config("kitti").data
    s = PairSample(src=src, ref=ref, transform=z["transform"], meta={"index": 0})
    with pytest.raises(ValueError, match="give one neighbour limit per stage"):
        make_batch(s, cfg, training=False)
    cfg = cfg.replace(neighbor_limits=calibrate_neighbor_limits([(src, ref)], cfg))
    assert len(cfg.neighbor_limits) == 5 and min(cfg.neighbor_limits) > 10
    b = make_batch(s, cfg, training=True, seed=0, epoch=0)
    assert b.budget()[:5] in budget_ladder(cfg) and b.budget()[:5] != budget_ladder(cfg)[-1]
    assert b.corr_mask.sum() > 100 and (b.patch_overlap > cfg.positive_overlap).sum() > 10
    assert 0.2 < b.fine_overlap[0, : b.lengths[0, 1]].mean() < 0.9
