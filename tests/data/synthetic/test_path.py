"""The hand-held scanning path and the "varied" rooms of the synthetic indoor benchmark: determinism, the options'
validation, free space, per-fragment spacing, the v1 / v2 bookkeeping and the pair statistics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gmonet_jax.data import synthetic as syn
from gmonet_jax.geometry import inverse_transform

PATH = syn.SyntheticConfig(train_scenes=1, val_scenes=0, test_scenes=1, fragments_per_scene=8,
                           frames_per_fragment=2, image_width=48, image_height=36, max_pairs_per_band=6,
                           trajectory="path", scene_style="varied")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


@pytest.fixture(scope="module")
def path_root(tmp_path_factory) -> Path:
    return syn.generate_dataset(tmp_path_factory.mktemp("synth_path") / "p", PATH, progress=False)


def test_same_seed_gives_byte_identical_files(path_root, tmp_path):
    again = syn.generate_dataset(tmp_path / "again", PATH, progress=False)
    a, b = _files(path_root), _files(again)
    assert sorted(a) == sorted(b) and len(a) > 10
    assert not [k for k in a if a[k] != b[k]]
    info = json.loads((path_root / syn.INFO_FILE).read_text())
    assert info["version"] == syn.SYNTHETIC_VERSION_V2
    assert info["config"]["trajectory"] == "path" and info["config"]["scene_style"] == "varied"
    assert syn.SyntheticConfig(**info["config"]) == PATH
    assert info["pairs"]["train"] > 0 and info["pairs"]["3DMatch"] > 0


def test_workers_give_the_same_files(path_root, tmp_path):
    two = syn.generate_dataset(tmp_path / "two", PATH, progress=False, workers=2)
    assert _files(two) == _files(path_root)
    with pytest.raises(ValueError, match="workers"):
        syn.generate_dataset(tmp_path / "zero", PATH, progress=False, workers=0)


def test_original_settings_keep_the_original_info():
    d = syn.DEFAULT_CONFIG.to_dict()
    assert not {"trajectory", "path_step_m", "path_step_deg", "path_clearance", "scene_style"} & set(d)
    assert syn.DEFAULT_CONFIG.version == syn.SYNTHETIC_VERSION == "v1"
    assert syn.SyntheticConfig(**d) == syn.DEFAULT_CONFIG
    # a field that differs from its default is recorded, so such a dataset is never taken for a v1 one
    assert syn.DEFAULT_CONFIG.replace(path_step_m=0.2).to_dict()["path_step_m"] == 0.2
    assert syn.DEFAULT_CONFIG.replace(scene_style="varied").version == "v2"


def test_default_cache_dir_names_other_settings_apart(monkeypatch, tmp_path):
    monkeypatch.setenv("GMONET_CACHE", str(tmp_path))
    v1 = syn.default_cache_dir(0)
    assert v1 == tmp_path / "synthetic3dmatch-v1-seed0"
    assert syn.default_cache_dir(0, syn.DEFAULT_CONFIG.replace(seed=5)) == v1
    path = syn.default_cache_dir(0, syn.DEFAULT_CONFIG.replace(trajectory="path"))
    assert path.name.startswith("synthetic3dmatch-v2-") and path.name.endswith("-seed0")
    other = syn.default_cache_dir(0, syn.DEFAULT_CONFIG.replace(trajectory="path", path_step_deg=4.0))
    small = syn.default_cache_dir(0, syn.DEFAULT_CONFIG.replace(train_scenes=3))
    assert len({v1, path, other, small}) == 4 and small.name.startswith("synthetic3dmatch-v1-")


@pytest.mark.parametrize(("field", "value"), [
    ("trajectory", "spiral"), ("scene_style", "fancy"), ("path_step_m", 0.0), ("path_step_m", 3.0),
    ("path_step_deg", 0.0), ("path_step_deg", 120.0), ("path_clearance", 0.0), ("path_clearance", 2.0),
    ("path_step_m", "0.3"), ("path_step_deg", True),
])
def test_bad_path_options_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        syn.SyntheticConfig(**{field: value})


def test_build_scene_styles():
    with pytest.raises(ValueError, match="style"):
        syn.build_scene(np.random.default_rng(0), style="baroque")
    with pytest.raises(ValueError, match="bedroom"):
        syn.build_scene(np.random.default_rng(0), layout="bedroom")  # a "varied" layout only
    for k, layout in enumerate(syn.VARIED_LAYOUTS):
        scene = syn.build_scene(np.random.default_rng(k), layout=layout, style="varied")
        assert scene.layout == layout and len(scene.object_dark) > 12
        assert scene.face_object.max() == len(scene.object_dark) - 1
        # inside the shell (0.1 m walls; a plant's leaves or a turned box on a wall shelf may touch into a wall)
        assert np.all(np.abs(scene.vertices[:, :2]) <= scene.size[:2] / 2 + 0.2)


def _room_with_a_block() -> tuple[syn.Scene, tuple[float, float, float, float]]:
    """A 6 x 5 x 2.8 m room (floor/ceiling object 0, walls object 1) with one 1.6 x 1 m block (object 2)."""
    hx, hy, sz, t = 3.0, 2.5, 2.8, 0.1
    soup = syn.TriangleSoup()
    soup.add([syn.box((-hx - t, -hy - t, -t), (hx + t, hy + t, 0.0)),
              syn.box((-hx - t, -hy - t, sz), (hx + t, hy + t, sz + t))])
    soup.add([syn.box((-hx - t, -hy - t, 0.0), (hx + t, -hy, sz)), syn.box((-hx - t, hy, 0.0), (hx + t, hy + t, sz)),
              syn.box((-hx - t, -hy, 0.0), (-hx, hy, sz)), syn.box((hx, -hy, 0.0), (hx + t, hy, sz))])
    block = (-0.5, -1.0, 1.1, 0.0)
    soup.add([syn.box((block[0], block[1], 0.0), (block[2], block[3], 0.9))])
    v, f, fo, dk = soup.arrays()
    return syn.Scene(v, f, fo, dk, np.array([2 * hx, 2 * hy, sz]), "test"), block


def test_path_keeps_clear_of_walls_and_furniture():
    scene, (x0, y0, x1, y1) = _room_with_a_block()
    free = syn.free_space(scene)
    cx, cy = free.centre(np.argwhere(free.occupied)).T
    near = (cx > x0 - 0.05) & (cx < x1 + 0.05) & (cy > y0 - 0.05) & (cy < y1 + 0.05)
    assert near.all() and near.sum() > 0.9 * (x1 - x0) * (y1 - y0) / 0.05 ** 2  # the block, all of it, only it
    assert free.clearance_at(np.array([0.3, 1.0])) == pytest.approx(1.0, abs=0.05)  # 1 m from the block's side
    for seed in range(3):
        poses = syn.scan_path(np.random.default_rng(seed), scene, 120, 5, step_m=0.3, step_deg=8.0, clearance=0.5)
        xy = poses[:, :2, 3]
        # exact distances to the walls and to the block's footprint, not through the grid
        to_walls = np.minimum(3.0 - np.abs(xy[:, 0]), 2.5 - np.abs(xy[:, 1]))
        dx = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - xy[:, 1], xy[:, 1] - y1), 0.0)
        assert to_walls.min() >= 0.5 - 0.05 and np.hypot(dx, dy).min() >= 0.5 - 0.05, seed
        assert np.all((poses[:, 2, 3] > 1.2) & (poses[:, 2, 3] < 1.7))
        assert np.ptp(xy, axis=0).max() > 1.0  # it walks


def test_path_stays_in_free_space_of_varied_rooms():
    for k, layout in enumerate(syn.VARIED_LAYOUTS):
        scene = syn.build_scene(np.random.default_rng(10 + k), layout=layout, style="varied")
        free = syn.free_space(scene)
        _, _, guard = syn.walkable(free, 0.5)
        poses = syn.scan_path(np.random.default_rng(k), scene, 60, 3, free=free)
        assert guard > 0.15, layout
        # the clearance field is bilinear between 5 cm cells: within half a cell of the true distance
        assert free.clearance_at(poses[:, :2, 3]).min() >= guard - free.cell.max(), layout


@pytest.mark.parametrize(("step_m", "step_deg"), [(0.3, 8.0), (0.12, 3.0), (0.6, 20.0)])
def test_consecutive_fragments_are_within_the_spacing(step_m, step_deg):
    cfg = PATH.replace(path_step_m=step_m, path_step_deg=step_deg, frames_per_fragment=3, fragments_per_scene=12)
    scene = syn.build_scene(np.random.default_rng(3), cfg.room_size, style="varied", layout="living")
    fine = syn.scan_path(np.random.default_rng(4), scene, 12 * 3, 3, step_m, step_deg, cfg.path_clearance)
    poses = fine[::3]
    rel = [inverse_transform(a) @ b for a, b in zip(poses[:-1], poses[1:], strict=True)]
    angles = np.array([_angle_deg(r[:3, :3]) for r in rel])
    shifts = np.array([np.linalg.norm(r[:3, 3]) for r in rel])
    assert angles.max() <= step_deg + 1e-6 and shifts.max() <= step_m + 1e-9
    assert angles.mean() > 0.2 * step_deg and shifts.mean() > 0.3 * step_m  # it does turn and walk
    # every pair of samples one fragment apart, not only the fragments' first frames
    all_angles = [_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(fine[:-3], fine[3:], strict=True)]
    assert max(all_angles) <= step_deg + 1e-6


def test_generate_scene_path_poses_match_the_fragments(path_root):
    scene, poses, fragments, pairs, _ = syn.generate_scene(PATH, "train", 0)
    assert scene.layout == syn.VARIED_LAYOUTS[0] and poses.shape == (8, 4, 4)
    stored = syn.dataset.read_poses(path_root / "data" / "train" / "synth-train-000" / "poses.log")
    np.testing.assert_allclose(stored, poses, atol=1e-7)
    for k, frag in enumerate(fragments):
        np.testing.assert_array_equal(np.load(path_root / "data" / "train" / "synth-train-000" /
                                              f"cloud_bin_{k}.npy"), frag)
    rel = [_angle_deg((inverse_transform(a) @ b)[:3, :3]) for a, b in zip(poses[:-1], poses[1:], strict=True)]
    assert max(rel) <= PATH.path_step_deg + 1e-6


def test_pair_statistics():
    rot = np.eye(4)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    rot[:2, :2] = [[c, -s], [s, c]]
    rot[:3, 3] = [0.3, 0.4, 0.0]
    t = np.stack([np.eye(4), rot, rot, np.eye(4)])
    out = syn.pair_statistics(t, [1.0, 0.5, 0.2, 0.05])
    assert out["3DMatch"]["pairs"] == 2 and out["3DLoMatch"]["pairs"] == 1
    assert out["3DMatch"]["rotation_median_deg"] == pytest.approx(15.0)
    assert out["3DLoMatch"]["rotation_p90_deg"] == pytest.approx(30.0)
    assert out["3DLoMatch"]["translation_median_m"] == pytest.approx(0.5)
    np.testing.assert_allclose(syn.rotation_angle_deg(t), [0.0, 30.0, 30.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="overlaps"):
        syn.pair_statistics(t, [0.5])


def test_statistics_per_band(path_root):
    stats = syn.synthetic_statistics(path_root, "train")
    bands = stats["bands"]
    assert bands["3DMatch"]["pairs"] + bands["3DLoMatch"]["pairs"] == stats["pairs"]
    assert 0.0 <= bands["3DMatch"]["rotation_median_deg"] <= 60.0


def test_cli_presets_and_path_options(path_root, tmp_path, capsys):
    from experiments.make_synthetic import build_config, main, parse_args

    assert syn.WORLD_CONFIG.train_scenes >= 100 and syn.WORLD_CONFIG.trajectory == "path"
    cfg = build_config(parse_args(["--out", "x", "--preset", "world", "--scenes", "3", "--path-step-deg", "5"]))
    assert cfg == syn.WORLD_CONFIG.replace(train_scenes=3, path_step_deg=5.0)
    assert build_config(parse_args(["--out", "x"])) == syn.DEFAULT_CONFIG
    assert main(["--out", str(tmp_path / "y"), "--trajectory", "path", "--path-clearance", "4", "--no-progress"]) == 2
    assert "path_clearance" in capsys.readouterr().err and not (tmp_path / "y").exists()
    # the same --out asked with the loop: refused, naming what differs
    args = ["--out", str(path_root), "--scenes", "1", "--val-scenes", "0", "--test-scenes", "1", "--fragments", "8",
            "--frames", "2", "--image-size", "48", "36", "--max-pairs", "6", "--no-progress"]
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 2 and "trajectory: 'path' there, 'loop' asked" in capsys.readouterr().err
    assert main([*args, "--trajectory", "path", "--scene-style", "varied"]) == 0
    assert "reusing the existing synthetic dataset" in capsys.readouterr().out


def test_cli_default_takes_the_presets_world(path_root, monkeypatch):
    """``--default --preset world`` makes (or reuses) the cached world that ``data.synthetic_world = "world"``
    trains on: the cache folder named after WORLD_CONFIG, with the given workers."""
    from experiments import make_synthetic

    seen = {}

    def fake(root, *, seed, progress, config, workers):
        seen.update(root=root, seed=seed, config=config, workers=workers)
        return path_root  # a complete (tiny) dataset, for what the command does after it

    monkeypatch.setattr(make_synthetic.syn, "ensure_default_dataset", fake)
    assert make_synthetic.main(["--default", "--preset", "world", "--workers", "2", "--no-progress"]) == 0
    assert seen == dict(root=None, seed=0, config=syn.WORLD_CONFIG, workers=2)
    assert syn.default_cache_dir(0, syn.WORLDS["world"]) != syn.default_cache_dir(0, syn.WORLDS["default"])


def test_every_named_world_is_a_valid_synthetic_world_and_has_its_own_cache():
    """``DataConfig.synthetic_world`` accepts exactly the names of WORLDS; each world caches in its own folder;
    the demo world is the big world's generator on fewer rooms."""
    from gmonet_jax.config import check_config, get_config

    cfg = get_config("cpu_demo")
    for name in syn.WORLDS:
        assert check_config(cfg.replace(data=cfg.data.replace(synthetic_world=name))) == []
    assert check_config(cfg.replace(data=cfg.data.replace(synthetic_world="mars")))
    assert len({syn.default_cache_dir(0, c) for c in syn.WORLDS.values()}) == len(syn.WORLDS)
    assert syn.DEMO_CONFIG.replace(train_scenes=150, val_scenes=10, test_scenes=8) == syn.WORLD_CONFIG
