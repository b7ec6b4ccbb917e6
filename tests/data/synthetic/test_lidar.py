"""Synthetic outdoor LiDAR: ring structure, range limits, determinism, the KITTI layout read by KittiSource."""

from __future__ import annotations

import numpy as np
import pytest

from gmonet_jax.data.labels import overlap_ratio
from gmonet_jax.data.sources import KittiSource, read_kitti_calib, read_kitti_poses
from gmonet_jax.data.synthetic import lidar as L

# a small, fast configuration: 1 deg azimuth steps, short sequences
TINY = L.SyntheticLidarConfig(seed=3, train_sequences=(0,), val_sequences=(), test_sequences=(8,),
                              sequence_length=45.0, lidar=L.LidarConfig(azimuth_resolution_deg=1.0))


@pytest.fixture(scope="module")
def street():
    return L.sequence_trajectory(TINY, 0)


def _elevation_deg(pts):
    return np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))


def test_scan_has_64_rings_at_the_configured_elevations(street):
    scene, velo = street
    lidar = L.SpinningLidar(scene, TINY.lidar)
    scan = lidar.scan(velo[5], np.random.default_rng(0))
    assert scan.dtype == np.float32 and scan.shape[1] == 4
    el = _elevation_deg(scan[:, :3].astype(np.float64))
    beams = L.beam_elevations(TINY.lidar)
    assert len(beams) == 64 and beams[0] == 2.0 and beams[-1] == -24.8
    nearest = np.abs(el[:, None] - beams[None]).argmin(1)
    # range noise acts along the ray, so every point lies on its beam's cone (float32 rounding only)
    assert np.abs(el - beams[nearest]).max() < 1e-3
    assert len(np.unique(nearest)) == 64  # every beam returns somewhere in a street
    # the elevations are 64 tight clusters: the largest gap inside a cluster is far below the beam spacing
    spacing = (beams[0] - beams[-1]) / 63
    srt = np.sort(el)
    gaps = np.diff(srt)
    assert (gaps > 0.5 * spacing).sum() == 63
    # azimuths are the configured firing grid
    az = np.degrees(np.arctan2(scan[:, 1], scan[:, 0])) % 360.0
    assert np.abs(((az + 0.5) % 1.0) - 0.5).max() < 1e-2
    assert 0 <= scan[:, 3].min() and scan[:, 3].max() < 1.0 and scan[:, 3].std() > 0.01


@pytest.mark.parametrize("min_range,max_range", [(2.5, 80.0), (4.0, 25.0)])
def test_scan_respects_range_limits(street, min_range, max_range):
    scene, velo = street
    cfg = TINY.lidar.replace(min_range=min_range, max_range=max_range, range_noise=0.02)
    scan = L.SpinningLidar(scene, cfg).scan(velo[3], np.random.default_rng(1))
    r = np.linalg.norm(scan[:, :3].astype(np.float64), axis=1)
    assert r.min() >= min_range - 1e-4 and r.max() <= max_range + 1e-4
    # the limits bind: returns come close to both ends (the ground near the car, buildings far away)
    assert r.min() < min_range + 1.5 and r.max() > max_range - 5.0
    # range noise is there: the ground (z ~ -1.73) is not a perfect plane
    ground = scan[(scan[:, 2] < -1.5) & (r < 15)]
    assert 0.005 < ground[:, 2].std() < 0.2


def test_noise_free_ground_lies_at_sensor_height(street):
    scene, velo = street
    cfg = TINY.lidar.replace(range_noise=0.0, dropout=0.0)
    scan = L.SpinningLidar(scene, cfg).scan(velo[0], np.random.default_rng(0))
    world = scan[:, :3] @ velo[0][:3, :3].T + velo[0][:3, 3]
    # sensor-frame points mapped with the pose land exactly on the ground plane z = 0 (a pose / frame mix-up
    # would tilt or lift them)
    assert (np.abs(world[:, 2]) < 1e-4).mean() > 0.3 and world[:, 2].min() > -1e-4


def test_invalid_config_names_the_field():
    with pytest.raises(ValueError, match="azimuth_resolution_deg"):
        L.LidarConfig(azimuth_resolution_deg=0.0)
    with pytest.raises(ValueError, match="max_range"):
        L.LidarConfig(min_range=10.0, max_range=5.0)
    with pytest.raises(ValueError, match="test_sequences: 3"):
        L.SyntheticLidarConfig(test_sequences=(3,))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return L.generate_dataset(tmp_path_factory.mktemp("lidar") / "kitti", TINY, progress=False)


def test_written_layout_is_read_by_kitti_source(dataset):
    info = L.read_info(dataset)
    assert L.split_sequences(dataset) == {"train": (0,), "val": (), "test": (8,)}
    for seq in (0, 8):
        d = dataset / "sequences" / f"{seq:02d}"
        assert (d / "calib.txt").is_file() and (dataset / "poses" / f"{seq:02d}.txt").is_file()
        np.testing.assert_allclose(read_kitti_calib(d / "calib.txt"), L.KITTI_TR)
        poses = read_kitti_poses(dataset / "poses" / f"{seq:02d}.txt")
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)  # KITTI: world = the first cam0 frame
        assert len(poses) == info["sequences"][f"{seq:02d}"]["frames"]
    src = KittiSource(dataset, "train", layout="raw", sequences=(0,), voxel_size=0.3)
    assert len(src) == info["pairs"]["train"] >= 3
    _, velo = L.sequence_trajectory(TINY, 0)
    for i in range(len(src)):
        s = src[i]
        assert s.meta["scene"] == "00" and s.meta["benchmark"] == "KITTI"
        # poses + calib give the velodyne-frame ground truth
        gt = L.relative_transform_from_velo(velo, s.meta["src_id"], s.meta["ref_id"])
        assert np.abs(s.transform - gt).max() < 1e-6
        assert 8.0 < np.linalg.norm(s.transform[:3, 3]) <= 10.5  # standard pairing: just under 10 m of driving
        ov = overlap_ratio(s.src, s.ref, s.transform, 0.6)
        wrong = overlap_ratio(s.src, s.ref, np.linalg.inv(s.transform), 0.6)
        assert ov > 0.4 and ov > wrong + 0.15
    # the test split through the helper
    assert len(L.kitti_source(dataset, "test")) == info["pairs"]["test"]
    with pytest.raises(ValueError, match="unknown split"):
        L.kitti_source(dataset, "bench")


def test_generation_is_deterministic(dataset, tmp_path):
    again = L.generate_dataset(tmp_path / "again", TINY.replace(test_sequences=()), progress=False)
    for f in sorted((dataset / "sequences" / "00").rglob("*")):
        if f.is_file():
            assert f.read_bytes() == (again / f.relative_to(dataset)).read_bytes(), f
    assert (dataset / "poses" / "00.txt").read_bytes() == (again / "poses" / "00.txt").read_bytes()
    with pytest.raises(FileExistsError, match="already exists"):
        L.generate_dataset(again, TINY, progress=False)


def test_ensure_default_dataset_refuses_foreign_folder(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "junk.txt").write_text("not a dataset")
    with pytest.raises(FileExistsError, match="not a complete synthetic LiDAR dataset"):
        L.ensure_default_dataset(tmp_path / "x", progress=False)
    with pytest.raises(FileNotFoundError, match="not a synthetic LiDAR dataset"):
        L.read_info(tmp_path / "x")


def test_scans_resemble_the_real_kitti_scan(shared_data, street):
    """Point count and range profile of a synthetic sweep at the default resolution vs the shared seq-05 scan."""
    from gmonet_jax.data.io import load_kitti_bin
    from gmonet_jax.data.pyramid import grid_subsample

    path = shared_data / "kitti" / "seq05" / "velodyne" / "000540.bin"
    if not path.is_file():
        pytest.skip("shared/data/kitti absent")
    real = load_kitti_bin(path)
    scene, velo = street
    syn = L.SpinningLidar(scene, L.DEFAULT_CONFIG.lidar).scan(velo[10], np.random.default_rng(0))[:, :3]
    rr, rs = np.linalg.norm(real, axis=1), np.linalg.norm(syn, axis=1)
    assert 0.2 < len(syn) / len(real) < 1.0  # 0.3 deg firings vs the HDL-64E's ~0.17 deg
    assert rs.max() > 50 and np.median(rs) < 15 and np.median(rr) < 15  # mostly near ground + far structure
    n_real, n_syn = len(grid_subsample(real, 0.3)), len(grid_subsample(syn, 0.3))
    assert 0.25 < n_syn / n_real < 2.0


def test_make_synthetic_kitti_cli(tmp_path, capsys):
    import json

    from experiments import make_synthetic_kitti

    out = tmp_path / "k"
    assert make_synthetic_kitti.main(["--out", str(out), "--train", "1", "--val", "", "--test", "9",
                                      "--length", "25", "--azimuth-res", "2", "--beams", "32", "--no-progress"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["splits"] == {"train": [1], "val": [], "test": [9]} and rep["pairs"]["train"] >= 1
    scan = np.fromfile(next((out / "sequences" / "01" / "velodyne").glob("*.bin")), np.float32).reshape(-1, 4)
    el = np.degrees(np.arctan2(scan[:, 2], np.hypot(scan[:, 0], scan[:, 1])))
    ring = (2.0 - el) / (26.8 / 31)  # beam index, integral up to float32 rounding
    assert np.abs(ring - np.round(ring)).max() < 1e-3 and len(np.unique(np.round(ring))) == 32
    with pytest.raises(SystemExit, match="exactly one of"):
        make_synthetic_kitti.main([])
    with pytest.raises(SystemExit, match="test_sequences: 2"):
        make_synthetic_kitti.main(["--out", str(tmp_path / "x"), "--test", "2"])
