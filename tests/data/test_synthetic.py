"""Synthetic indoor benchmark: determinism, GT consistency, layout read by the 3DMatch source, splits, errors."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from gmonet_jax.data import synthetic as syn
from gmonet_jax.data.labels import overlap_ratio
from gmonet_jax.data.sources import ThreeDMatchSource, read_benchmark
from gmonet_jax.data.synthetic import dataset as syn_dataset
from gmonet_jax.geometry import check_rigid, make_transform, random_rotation

TINY = syn.SyntheticConfig(train_scenes=1, val_scenes=1, test_scenes=1, fragments_per_scene=8,
                           frames_per_fragment=2, image_width=64, image_height=48, max_pairs_per_band=6)
META = ("train", "val", "3DMatch", "3DLoMatch")


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    return syn.generate_dataset(tmp_path_factory.mktemp("synth") / "tiny", TINY, progress=False)


def _records(root: Path, name: str) -> list[dict]:
    with open(root / "metadata" / f"{name}.pkl", "rb") as fh:
        return pickle.load(fh)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files(tiny_root, tmp_path):
    again = syn.generate_dataset(tmp_path / "again", TINY, progress=False)
    a, b = _files(tiny_root), _files(again)
    assert sorted(a) == sorted(b)
    assert len(a) > 20
    differing = [k for k in a if a[k] != b[k]]
    assert not differing, f"files differ between two runs with the same seed: {differing[:5]}"
    other = syn.generate_dataset(tmp_path / "other", TINY.replace(seed=1), progress=False)
    c = _files(other)
    frag = "data/train/synth-train-000/cloud_bin_0.npy"
    assert c[frag] != a[frag], "a different seed must give a different dataset"


def test_layout_and_pickle_format(tiny_root):
    info = json.loads((tiny_root / syn.INFO_FILE).read_text())
    assert info["version"] == syn.SYNTHETIC_VERSION and info["config"]["seed"] == 0
    for name in META:
        recs = _records(tiny_root, name)
        assert len(recs) == info["pairs"][name]
        for r in recs:
            assert list(r) == sorted(r)  # sorted keys: deterministic pickles
            assert set(r) == {"frag_id0", "frag_id1", "overlap", "pcd0", "pcd1", "rotation", "scene_name",
                              "translation"}
            assert r["rotation"].shape == (3, 3) and r["translation"].shape == (3,)
            assert r["pcd0"].endswith(f"/{r['scene_name']}/cloud_bin_{r['frag_id0']}.npy")
            assert r["frag_id0"] < r["frag_id1"]
    assert _records(tiny_root, "3DMatch") and _records(tiny_root, "train") and _records(tiny_root, "val")
    frag = np.load(tiny_root / "data" / "test" / "synth-test-000" / "cloud_bin_0.npy")
    assert frag.dtype == np.float32 and frag.ndim == 2 and frag.shape[1] == 3 and len(frag) > 1000
    # 3DMatch resolution: at most one point per 2.5 cm voxel of the grid floor(x / 0.025)
    keys = np.floor(frag.astype(np.float64) / TINY.voxel_size).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(frag)
    assert np.median(frag[:, 2]) > 0.5  # camera frame: points in front of the camera (z forward)


def test_gt_transforms_map_src_onto_ref(tiny_root):
    rng = np.random.default_rng(0)
    bands = {"3DMatch": [TINY.high_band], "3DLoMatch": [TINY.low_band], "train": [TINY.high_band, TINY.low_band],
             "val": [TINY.high_band, TINY.low_band]}
    checked = 0
    for name in META:
        for r in _records(tiny_root, name):
            src, ref = np.load(tiny_root / "data" / r["pcd1"]), np.load(tiny_root / "data" / r["pcd0"])
            gt = check_rigid(make_transform(r["rotation"], r["translation"]))
            ov = overlap_ratio(src, ref, gt, TINY.overlap_radius)
            assert ov == pytest.approx(r["overlap"], abs=1e-12)
            assert any(lo <= ov < hi for lo, hi in bands[name]), (name, r["scene_name"], ov)
            wrong = make_transform(random_rotation(rng), rng.uniform(-1.0, 1.0, 3)) @ gt
            assert overlap_ratio(src, ref, wrong, TINY.overlap_radius) < 0.3 * ov
            checked += 1
    assert checked >= 10


def test_benchmark_files_agree_with_metadata(tiny_root):
    from gmonet_jax.registration.metrics import gt_info_error

    for bench in ("3DMatch", "3DLoMatch"):
        scenes = read_benchmark(tiny_root / "metadata" / "benchmarks", bench)
        recs = _records(tiny_root, bench)
        assert sum(len(s.pairs) for s in scenes.values()) == len(recs)
        for r in recs:
            b = scenes[r["scene_name"]]
            assert b.num_fragments == TINY.fragments_per_scene
            key = (r["frag_id0"], r["frag_id1"])
            gt = make_transform(r["rotation"], r["translation"])
            np.testing.assert_allclose(b.transforms[key], gt, atol=1e-7)
            info = b.infos[key]
            np.testing.assert_allclose(info, info.T, atol=1e-3)
            assert np.linalg.eigvalsh(info).min() > 0
            np.testing.assert_allclose(info[:3, :3], info[0, 0] * np.eye(3))
            assert b.overlaps[key] == pytest.approx(r["overlap"], abs=1e-4)
            # the info matrix measures the overlap's RMSE: 1 cm shift -> error 1e-4, a 0.5 m shift fails RR
            shift = np.eye(4)
            shift[:3, 3] = [0.01, 0.0, 0.0]
            assert gt_info_error(gt @ shift, gt, info) == pytest.approx(1e-4, rel=1e-3)
            shift[:3, 3] = [0.5, 0.0, 0.0]
            assert gt_info_error(gt @ shift, gt, info) > 0.2 ** 2


def test_threedmatch_source_reads_the_layout(tiny_root):
    for split, meta in (("train", "train"), ("val", "val"), ("3DMatch", "3DMatch"), ("3DLoMatch", "3DLoMatch")):
        src = ThreeDMatchSource(tiny_root, split=split)
        recs = _records(tiny_root, meta)
        assert len(src) == len(recs)
        for k in range(len(src)):
            s = src[k]
            assert s.meta["scene"] == recs[k]["scene_name"]
            assert (s.meta["ref_id"], s.meta["src_id"]) == (recs[k]["frag_id0"], recs[k]["frag_id1"])
            np.testing.assert_array_equal(s.src, np.load(tiny_root / "data" / recs[k]["pcd1"]))
            assert overlap_ratio(s.src, s.ref, s.transform, TINY.overlap_radius) == pytest.approx(s.meta["overlap"])
    assert len(ThreeDMatchSource(tiny_root, split="test", benchmark="3DLoMatch")) == len(_records(tiny_root,
                                                                                                 "3DLoMatch"))


def test_splits_are_disjoint_by_scene(tiny_root):
    scenes = {name: {r["scene_name"] for r in _records(tiny_root, name)} for name in META}
    test = scenes["3DMatch"] | scenes["3DLoMatch"]
    assert scenes["train"] and scenes["val"] and test
    assert not scenes["train"] & scenes["val"] and not scenes["train"] & test and not scenes["val"] & test
    on_disk_test = {p.name for p in (tiny_root / "data" / "test").iterdir()}
    on_disk_train = {p.name for p in (tiny_root / "data" / "train").iterdir()}
    assert test <= on_disk_test and not on_disk_test & on_disk_train
    assert scenes["train"] | scenes["val"] <= on_disk_train
    for name in ("train", "val"):
        assert all(r["pcd0"].startswith("train/") for r in _records(tiny_root, name))


@pytest.mark.parametrize(("field", "value", "match"), [
    ("train_scenes", -1, "train_scenes"),
    ("fragments_per_scene", 1, "fragments_per_scene"),
    ("frames_per_fragment", 0, "frames_per_fragment"),
    ("high_band", (0.6, 0.4), "high_band"),
    ("low_band", (0.1, 1.2), "low_band"),
    ("low_band", (0.1, 0.4), "overlap"),  # reaches into the (0.3, 1.0) high band
    ("max_range", 0.1, "max_range"),
    ("voxel_size", 0.0, "voxel_size"),
    ("dropout", 1.0, "dropout"),
])
def test_bad_config_raises_clear_error(field, value, match):
    with pytest.raises(ValueError, match=match):
        syn.SyntheticConfig(**{field: value})


def test_bad_types_and_targets(tiny_root, tmp_path):
    with pytest.raises(TypeError, match="test_scenes"):
        syn.SyntheticConfig(test_scenes=2.5)
    with pytest.raises(ValueError, match="must be >= 1"):
        syn.SyntheticConfig(train_scenes=0, val_scenes=0, test_scenes=0)
    with pytest.raises(FileExistsError, match="already exists"):
        syn.generate_dataset(tiny_root, TINY, progress=False)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "file.txt").write_text("not a dataset")
    with pytest.raises(FileExistsError, match="not a complete synthetic dataset"):
        syn.ensure_default_dataset(junk)
    from experiments.make_synthetic import main

    with pytest.raises(SystemExit) as e:
        main(["--out", str(tmp_path / "x"), "--scenes", "-3", "--no-progress"])
    assert e.value.code == 2
    assert not (tmp_path / "x").exists()


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def boom(cfg, split, index):
        calls.append(split)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(cfg, split, index)

    real = syn.generate_scene
    monkeypatch.setattr(syn_dataset, "generate_scene", boom)
    with pytest.raises(KeyboardInterrupt):
        syn.generate_dataset(tmp_path / "ds", TINY, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_ensure_default_dataset_reuses_a_complete_root(tiny_root, monkeypatch, tmp_path):
    stamp = (tiny_root / syn.INFO_FILE).stat().st_mtime_ns
    monkeypatch.setattr(syn_dataset, "generate_dataset", lambda *a, **k: pytest.fail("must not regenerate"))
    assert syn.ensure_default_dataset(tiny_root) == tiny_root
    assert (tiny_root / syn.INFO_FILE).stat().st_mtime_ns == stamp
    monkeypatch.setenv("GMONET_CACHE", str(tmp_path / "cache"))
    assert syn.default_cache_dir(3) == tmp_path / "cache" / f"synthetic3dmatch-{syn.SYNTHETIC_VERSION}-seed3"


def test_ensure_default_dataset_generates_once(tmp_path, capsys, caplog):
    root = syn.ensure_default_dataset(tmp_path / "cache" / "ds", seed=2, progress=False, config=TINY)
    assert syn.is_complete(root) and "generating the synthetic" in capsys.readouterr().err + caplog.text
    info = json.loads((root / syn.INFO_FILE).read_text())
    assert info["config"]["seed"] == 2 and info["config"]["fragments_per_scene"] == TINY.fragments_per_scene
    assert [p.name for p in (tmp_path / "cache").iterdir()] == ["ds"]  # no temporary directory left behind
    assert syn.ensure_default_dataset(root, seed=2, progress=False, config=TINY) == root
    assert "generating" not in capsys.readouterr().err


def test_voxel_first_point_keeps_the_first_point_of_each_voxel():
    pts = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.03, 0.0, 0.0], [-0.001, 0.0, 0.0],
                    [0.024, 0.001, 0.002]], np.float32)
    out = syn.voxel_first_point(pts, 0.025)
    np.testing.assert_array_equal(out, pts[[0, 2, 3]])


def test_ray_cast_depth_is_exact_without_noise():
    # empty 4 x 6 x 3 m room, camera at (0, 0, 1.5) looking along +x at the wall x = 2 (2 m away)
    v, f = syn.box((-2.0, -3.0, 0.0), (2.0, 3.0, 3.0))
    scene = syn.Scene(v, f, np.zeros(len(f), np.int64), np.zeros(1, bool), np.array([4.0, 6.0, 3.0]), "empty")
    cfg = syn.SyntheticConfig(image_width=32, image_height=24, noise_sigma0=0.0, noise_sigma_quad=0.0,
                              dropout=0.0, grazing_start_deg=89.0, grazing_stop_deg=90.0)
    pose = syn.camera_pose(np.array([0.0, 0.0, 1.5]), 0.0, 0.0, 0.0)
    renderer = syn.Renderer(scene, cfg)
    depth, keep = renderer.depth_frames(pose[None], np.random.default_rng(0))
    assert keep.all()
    np.testing.assert_allclose(depth, 2.0, atol=1e-5)  # the wall is a plane at depth z = 2 in the camera
    pts = renderer.fragment(pose[None], np.random.default_rng(0))
    np.testing.assert_allclose(pts[:, 2], 2.0, atol=1e-5)
    assert len(pts) == len(np.unique(np.floor(pts / 0.025).astype(int), axis=0))


def test_grazing_returns_are_dropped():
    # a single large floor plane seen by a level camera 1.2 m up: incidence grows towards the horizon
    v, f = syn.box((-200.0, -200.0, -0.1), (200.0, 200.0, 0.0))
    scene = syn.Scene(v, f, np.zeros(len(f), np.int64), np.zeros(1, bool), np.array([400.0, 400.0, 0.1]), "floor")
    cfg = syn.SyntheticConfig(image_width=32, image_height=48, fov_deg=90.0, max_range=300.0, noise_sigma0=0.0,
                              noise_sigma_quad=0.0, dropout=0.0)
    renderer = syn.Renderer(scene, cfg)
    pose = syn.camera_pose(np.array([0.0, 0.0, 1.2]), 0.0, 0.0, 0.0)
    _, keep = renderer.depth_frames(pose[None], np.random.default_rng(0))
    dirs = renderer.rays_cam @ pose[:3, :3].T
    below = dirs[:, 2] < 0
    angle = np.degrees(np.arccos(np.abs(dirs[:, 2]) / np.linalg.norm(dirs, axis=1)))  # to the floor normal
    assert not keep[0, ~below].any()  # sky: no return
    face_on = below & (angle < cfg.grazing_start_deg)
    grazing = below & (angle > cfg.grazing_stop_deg)
    assert face_on.sum() > 50 and grazing.sum() > 50
    assert keep[0, face_on].all()
    assert not keep[0, grazing].any()
    between = below & ~face_on & ~grazing
    assert 0.0 < keep[0, between].mean() < 1.0


def test_planar_fraction():
    rng = np.random.default_rng(0)
    plane = np.concatenate([rng.uniform(-1, 1, (3000, 2)), np.zeros((3000, 1))], 1)
    ball = rng.normal(size=(3000, 3))
    assert syn.planar_fraction(plane) == 1.0
    assert syn.planar_fraction(ball) < 0.02
    with pytest.raises(ValueError, match="at least"):
        syn.planar_fraction(plane[:10])


def test_statistics(tiny_root):
    stats = syn.synthetic_statistics(tiny_root, "test")
    assert stats["pairs"] == len(_records(tiny_root, "3DMatch")) + len(_records(tiny_root, "3DLoMatch"))
    assert sum(stats["overlap_hist"]) == stats["pairs"]
    assert 0.1 < stats["planar_fraction_mean"] < 1.0
    assert stats["points_min"] > 1000


def test_real_statistics(real_3dmatch):
    real = syn.real_statistics(real_3dmatch)
    assert real["fragments"] == 8 and 10000 < real["points_median"] < 30000
    assert real["pairs"] == sum(real["overlap_hist"])


def test_preview(tiny_root, tmp_path):
    png = syn.render_preview(tiny_root, tmp_path / "p.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10000
    with pytest.raises(ValueError, match="unknown scene"):
        syn.render_preview(tiny_root, tmp_path / "q.png", scene="no-such-scene")
