"""The Python API: gmonet_jax.register / describe, and the register command's output contract."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import gmonet_jax
from gmonet_jax import api
from gmonet_jax.errors import InputError


def _rre(a: np.ndarray, b: np.ndarray) -> float:
    r = a[:3, :3].T @ b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def real_pair(real_3dmatch):
    z = np.load(real_3dmatch / "7-scenes-redkitchen__0__1.npz")
    return z["src"], z["ref"], z["transform"]


def test_register_arrays_open3d_clouds_and_paths_agree(real_pair, tmp_path):
    import open3d as o3d

    src, ref, gt = real_pair
    base = gmonet_jax.register(src, ref, iterations=20000, seed=3)
    assert base.found and base.failure is None
    assert _rre(base.transformation, gt) < 5 and np.linalg.norm(base.transformation[:3, 3] - gt[:3, 3]) < 0.2
    assert base.fitness > 0.5 and base.num_inliers >= 10 and base.correspondence_set.shape == (base.num_inliers, 2)
    # the inlier set agrees with the transform on the described keypoints
    s = base.source_keypoints[base.correspondence_set[:, 0]]
    t = base.target_keypoints[base.correspondence_set[:, 1]]
    moved = s @ base.transformation[:3, :3].T + base.transformation[:3, 3]
    assert np.all(np.linalg.norm(moved - t, axis=1) < base.distance + 1e-6)
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src.astype(np.float64)))
    tensor = o3d.t.geometry.PointCloud(o3d.core.Tensor(ref.astype(np.float32)))
    np.save(tmp_path / "src.npy", src)
    o3d.io.write_point_cloud(str(tmp_path / "ref.ply"), o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(ref.astype(np.float64))))
    for a, b in ((legacy, tensor), (tmp_path / "src.npy", str(tmp_path / "ref.ply"))):
        other = gmonet_jax.register(a, b, iterations=20000, seed=3)
        np.testing.assert_allclose(other.transformation, base.transformation, atol=1e-6)
    assert set(base.to_json()) >= {"transformation", "found", "fitness", "inlier_rmse", "inliers", "seconds",
                                   "versions"}


def test_unrelated_clouds_are_not_found():
    rng = np.random.default_rng(0)
    res = gmonet_jax.register(rng.normal(size=(3000, 3)), rng.normal(size=(3000, 3)), voxel=0.05, iterations=2000)
    assert not res.found and res.failure
    assert res.to_json()["found"] is False


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(InputError, match="source has 2 valid point"):
        gmonet_jax.register(np.zeros((2, 3)), np.random.default_rng(0).normal(size=(100, 3)))
    with pytest.raises(InputError, match=r"target: expected an \(N, 3\) point array"):
        gmonet_jax.register(np.zeros((100, 3)), np.zeros((100,)))
    with pytest.raises(InputError, match="partner"):
        gmonet_jax.describe(np.zeros((100, 3)), checkpoint="model.npz")


def test_describe_plugs_into_open3d_ransac(real_pair):
    import open3d as o3d

    src, ref, gt = real_pair
    ds, dr = gmonet_jax.describe(src), gmonet_jax.describe(ref)
    fs, fr = ds.to_open3d_feature(), dr.to_open3d_feature()
    assert fs.dimension() == fr.dimension() == 33 and (fs.num(), fr.num()) == (len(ds.points), len(dr.points))
    # Open3D's RANSAC costs ~1 ms per iteration on 3000 correspondences here (and far more on all ~11k points):
    # the same objects, on 3000 described points of each cloud and 5000 seeded iterations
    rng = np.random.default_rng(0)
    i, j = rng.choice(len(ds.points), 3000, replace=False), rng.choice(len(dr.points), 3000, replace=False)
    ds = dataclasses.replace(ds, points=ds.points[i], features=ds.features[i], scores=ds.scores[i])
    dr = dataclasses.replace(dr, points=dr.points[j], features=dr.features[j], scores=dr.scores[j])
    o3d.utility.random.seed(0)
    reg = o3d.pipelines.registration
    result = reg.registration_ransac_based_on_feature_matching(
        ds.to_open3d_cloud(), dr.to_open3d_cloud(), ds.to_open3d_feature(), dr.to_open3d_feature(), True, 0.05,
        reg.TransformationEstimationPointToPoint(False), 3, [],
        reg.RANSACConvergenceCriteria(5000, 0.999))
    assert result.fitness > 0.3 and _rre(np.asarray(result.transformation), gt) < 10


def test_register_command_json_and_aligned_ply(real_pair, tmp_path, capsys):
    import open3d as o3d

    from experiments import register

    src, ref, _ = real_pair
    np.save(tmp_path / "src.npy", src)
    np.save(tmp_path / "ref.npy", ref)
    out = tmp_path / "res.json"
    register.main([str(tmp_path / "src.npy"), str(tmp_path / "ref.npy"), "--ransac-iterations", "20000", "--json",
                   str(out), "--save-aligned", str(tmp_path / "aligned.ply")])
    data = json.loads(out.read_text())
    assert data["found"] is True and len(data["transformation"]) == 4 and data["inliers"] >= 10
    assert set(data["seconds"]) >= {"describe", "match_ransac"} and data["versions"]["gmonet_jax"]
    cloud = o3d.io.read_point_cloud(str(tmp_path / "aligned.ply"))
    assert len(cloud.points) == len(src) + len(ref) and cloud.has_colors()
    capsys.readouterr()


def test_readme_python_block_runs(real_3dmatch, monkeypatch):
    """The README's "Use it from Python" code, run as written (from the repository root)."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    text = (root / "README.md").read_text()
    block = re.search(r"## Use it from Python\n\n```python\n(.*?)```", text, re.S).group(1)
    data = real_3dmatch / "7-scenes-redkitchen__0__1.npz"
    block = block.replace("../shared/data/3dmatch/7-scenes-redkitchen__0__1.npz", str(data))
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - our own documentation
    assert namespace["result"].found and namespace["moved"].shape == (len(namespace["pair"]["src"]), 3)
    assert namespace["feature"].dimension() == 33


def test_eval_json_has_per_pair_transforms_and_est_log_round_trips(real_3dmatch, tmp_path, capsys):
    from experiments import eval_3dmatch
    from gmonet_jax.data.sources import read_gt_log

    result = eval_3dmatch.main(["--features", "fpfh", "--pairs", str(real_3dmatch), "--limit", "2", "--samples",
                                "500", "--ransac-iterations", "5000", "--no-progress", "--missing-gt-info", "rmse",
                                "--est-log", str(tmp_path / "est"), "--json", str(tmp_path / "e.json")])
    rows = result["per_pair"]
    assert len(rows) == 2 and all(np.asarray(r["transform"]).shape == (4, 4) for r in rows)
    logs = sorted((tmp_path / "est").rglob("est.log"))
    assert logs
    est, n = read_gt_log(logs[0])
    assert n >= 2 and len(est) == 2
    for r in rows:
        np.testing.assert_allclose(est[(r["ref_id"], r["src_id"])], np.asarray(r["transform"]), atol=1e-12)
    saved = json.loads((tmp_path / "e.json").read_text())
    assert len(saved["per_pair"][0]["transform"]) == 4
    capsys.readouterr()


def test_quiet_and_verbose_logging(tmp_path, capsys):
    """Commands show the library's log records as plain lines; -q keeps warnings only."""
    import logging

    from experiments.common import setup_logging

    log = logging.getLogger("gmonet_jax.train")
    setup_logging()
    log.info("an info line")
    log.warning("a warning line")
    out, err = capsys.readouterr()
    assert "an info line" in out and "warning: a warning line" in err
    setup_logging(quiet=True)
    log.info("hidden")
    log.warning("shown")
    out, err = capsys.readouterr()
    assert "hidden" not in out and "warning: shown" in err
    setup_logging()


def test_register_with_the_lgr_estimator(tmp_path, capsys):
    """estimator='lgr' runs the network and LGR on the device (an untrained test-preset export: the contract,
    not the accuracy); without a checkpoint it is refused; the command takes --estimator."""
    import jax

    from experiments import register as register_cmd
    from gmonet_jax.checkpoint import export_numpy
    from gmonet_jax.config import get_config
    from gmonet_jax.model import gmonet
    from tests.registration.conftest import make_pair

    cfg = get_config("test")
    npz = export_numpy(gmonet.init_params(jax.random.PRNGKey(0), cfg.model), cfg, tmp_path / "m.npz")
    src, ref, _ = make_pair(0, n=3000)
    res = gmonet_jax.register(src, ref, checkpoint=npz, estimator="lgr")
    assert res.transformation.shape == (4, 4) and np.all(np.isfinite(res.transformation))
    assert "lgr" in res.seconds and res.num_correspondences == len(res.source_keypoints)
    assert res.found or res.failure
    with pytest.raises(InputError, match="needs a checkpoint"):
        gmonet_jax.register(src, ref, estimator="lgr")
    np.save(tmp_path / "src.npy", src)
    np.save(tmp_path / "ref.npy", ref)
    argv = [str(tmp_path / "src.npy"), str(tmp_path / "ref.npy"), "--checkpoint", str(npz), "--estimator", "lgr",
            "--json", str(tmp_path / "r.json")]
    try:
        register_cmd.main(argv)
    except SystemExit as e:  # an untrained network may fail to register: exit 3, never a crash
        assert e.code == register_cmd.EXIT_FAILED
    assert json.loads((tmp_path / "r.json").read_text())["transformation"]
    assert "LGR:" in capsys.readouterr().out


def test_eval_refuses_lgr_without_the_network(real_3dmatch, capsys):
    from experiments import eval_3dmatch

    with pytest.raises(SystemExit) as e:
        eval_3dmatch.main(["--pairs", str(real_3dmatch), "--features", "fpfh", "--estimator", "lgr", "--limit", "1"])
    assert e.value.code == 2 and "--estimator lgr needs the network" in capsys.readouterr().err


def test_named_preset_keeps_the_checkpoints_learned_dustbin_score(tmp_path):
    """``eval.lgr_ot_alpha`` is a weight of an imported model: under a named preset the API still takes the
    checkpoint's value (the preset's other settings apply)."""
    import jax

    from gmonet_jax.api import _features
    from gmonet_jax.checkpoint import export_numpy
    from gmonet_jax.config import get_config
    from gmonet_jax.model import gmonet

    cfg = get_config("test")
    stored = cfg.replace(eval=cfg.eval.replace(lgr_ot_alpha=0.75, ransac_iterations=7))
    path = export_numpy(gmonet.init_params(jax.random.PRNGKey(0), cfg.model), stored, tmp_path / "m.npz")
    describer, _, used = _features(path, 0.025, "test")
    assert used.eval.lgr_ot_alpha == describer.cfg.eval.lgr_ot_alpha == 0.75
    assert used.eval.ransac_iterations == cfg.eval.ransac_iterations


def _mirrored_room(n: int = 4000):
    """A room scan and its mirror image (x -> -x): no rigid transform maps one onto the other, yet the floor and
    the wall x = 0 coincide under the identity, so a wrong estimate finds plenty of fitness."""
    from tests.registration.conftest import room_points

    ref = room_points(np.random.default_rng(5), n).astype(np.float64)
    src = ref * np.array([-1.0, 1.0, 1.0])
    return src, ref


class _FakeLGR:
    """A describer whose LGR says it found ``transform``, supported by 14 of 897 matches within its own wider
    radius (10 cm off: inside LGR's 16 cm, outside the protocol's 5 cm) - the reported defect's numbers."""

    def __init__(self, transform):
        self.transform = transform

    def register_lgr(self, sample, eval_cfg):
        from gmonet_jax.registration.evaluate import Registration
        from gmonet_jax.registration.ransac import RansacResult

        rng = np.random.default_rng(0)
        src = sample.src.astype(np.float64)[rng.choice(len(sample.src), 897, replace=False)]
        ref = sample.ref.astype(np.float64)[rng.choice(len(sample.ref), 897, replace=False)]
        off = rng.normal(size=(14, 3))
        ref[:14] = src[:14] @ self.transform[:3, :3].T + self.transform[:3, 3] + 0.1 * off / np.linalg.norm(
            off, axis=1, keepdims=True)
        idx = np.arange(897)
        return Registration(RansacResult(self.transform, np.nan, np.nan, 14, 897, True), src, ref, idx, idx), 0.0, 0.0


def test_lgr_estimates_are_judged_as_ransac_ones(monkeypatch, tmp_path, capsys):
    """An LGR hypothesis that 14 of 897 matches support only within LGR's own 16 cm radius, on a mirrored scan,
    is not a registration: judged at the protocol's distance it has no support - found=False in the API, exit 3
    and no --out in the command (before, min_inliers and min_fitness were measured at LGR's radius)."""
    from experiments import register as register_cmd
    from gmonet_jax.config import get_config

    src, ref = _mirrored_room()
    cfg = get_config("3dmatch")
    cfg = cfg.replace(eval=cfg.eval.replace(lgr_acceptance_radius=0.16))
    monkeypatch.setattr(api, "_features", lambda *a: (_FakeLGR(np.eye(4)), "fake", cfg))
    res = gmonet_jax.register(src, ref, checkpoint="fake.npz", estimator="lgr")
    assert res.fitness > cfg.eval.min_fitness  # the mirror overlaps itself a lot under the identity
    assert not res.found and "0 of 897" in res.failure and res.distance == cfg.eval.ransac_distance == 0.05
    np.save(tmp_path / "s.npy", src)
    np.save(tmp_path / "r.npy", ref)
    (tmp_path / "fake.npz").write_bytes(b"")
    out = tmp_path / "T.txt"
    with pytest.raises(SystemExit) as e:
        register_cmd.main([str(tmp_path / "s.npy"), str(tmp_path / "r.npy"), "--checkpoint", str(tmp_path / "fake.npz"),
                           "--estimator", "lgr", "--out", str(out)])
    assert e.value.code == register_cmd.EXIT_FAILED and not out.exists()
    err = capsys.readouterr().err
    assert "registration FAILED" in err and "--ransac-iterations" not in err and "--estimator ransac" in err


def test_a_mirrored_scan_is_never_a_registration(real_3dmatch):
    """FPFH + RANSAC on a real fragment and its mirror image: FPFH matches the mirrored points well, and the best
    rigid transform lines up the points near the mirror plane (420 of 11567 matches, fitness 0.36 - found=True
    before); those agree on one plane only, so it is refused."""
    pair = np.load(real_3dmatch / "7-scenes-redkitchen__0__1.npz")
    ref = pair["ref"].astype(np.float64)
    res = gmonet_jax.register(ref * np.array([-1.0, 1.0, 1.0]), ref, iterations=5000)
    assert not res.found and "one plane" in res.failure, (res.fitness, res.num_inliers, res.num_correspondences)


def _fragment(folder, name: str, side: str):
    return np.load(folder / f"{name}.npz")[side].astype(np.float64)


@pytest.mark.parametrize("estimator", ["ransac", "lgr"])
def test_found_is_never_a_wrong_answer_on_hard_real_inputs(real_3dmatch, tmp_path, estimator):
    """The issue's probes: a real ~9 %-overlap pair (redkitchen fragments 34 -> 1) and a fragment against its own
    mirror image, with both estimators (RANSAC on FPFH, LGR on an untrained network). Whatever comes back as
    found is right (LGR's 177-degree-wrong estimate of the pair is refused as ambiguous: its best far hypothesis
    has 16 agreeing matches against 19), and the mirror - which no motion explains - is never found."""
    import jax

    from gmonet_jax.checkpoint import export_numpy
    from gmonet_jax.config import get_config
    from gmonet_jax.geometry import relative_rotation_error
    from gmonet_jax.model import gmonet

    frag1 = _fragment(real_3dmatch, "7-scenes-redkitchen__1__4", "ref")
    frag34 = _fragment(real_3dmatch, "7-scenes-redkitchen__0__34", "src")
    t_1_0 = np.linalg.inv(np.load(real_3dmatch / "7-scenes-redkitchen__0__1.npz")["transform"])
    gt = t_1_0 @ np.load(real_3dmatch / "7-scenes-redkitchen__0__34.npz")["transform"]  # 34 -> 1
    kw = dict(iterations=5000)
    if estimator == "lgr":
        cfg = get_config("test")
        kw = dict(estimator="lgr", checkpoint=export_numpy(gmonet.init_params(jax.random.PRNGKey(0), cfg.model),
                                                           cfg, tmp_path / "m.npz"))
    res = gmonet_jax.register(frag34, frag1, **kw)
    if res.found:
        est = res.transformation
        assert relative_rotation_error(est[:3, :3], gt[:3, :3]) < 15.0
        assert np.linalg.norm(est[:3, 3] - gt[:3, 3]) < 0.3
    mirror = gmonet_jax.register(frag1 * np.array([-1.0, 1.0, 1.0]), frag1, **kw)
    assert not mirror.found, (mirror.fitness, mirror.num_inliers, mirror.num_correspondences)


def test_the_version_is_pyprojects():
    import tomllib
    from pathlib import Path

    meta = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    assert gmonet_jax.__version__ == meta["project"]["version"]


def test_rotation_search_arguments():
    from tests.registration.conftest import make_pair

    src, ref, _ = make_pair(0, n=500)
    with pytest.raises(InputError, match="rotation_search must be 1 or 24 or 60"):
        gmonet_jax.register(src, ref, rotation_search=12)
    with pytest.raises(InputError, match="needs estimator='lgr'"):
        gmonet_jax.register(src, ref, rotation_search=24)


def test_a_million_point_scan_is_downsampled_and_said_so(real_pair):
    """Clouds over LARGE_INPUT_POINTS are voxel-downsampled before registration (work bounded by the scene),
    with a note naming the cloud, the voxel and the points kept; the dense scan registers as the sparse one."""
    from gmonet_jax.api import LARGE_INPUT_POINTS

    src, ref, gt = real_pair
    rng = np.random.default_rng(0)
    dense = np.repeat(np.asarray(src, np.float64), -(-1_000_000 // len(src)), axis=0)[:1_000_000]
    dense = dense + rng.normal(scale=0.003, size=dense.shape)  # a denser scanner's view of the same scene
    assert LARGE_INPUT_POINTS < len(dense) == 1_000_000
    res = gmonet_jax.register(dense, ref, iterations=20000, seed=3)
    (note,) = [n for n in res.notes if "downsampled" in n]
    assert note.startswith("source: 1,000,000 points voxel-downsampled at 0.01 to ")
    kept = int(note.split(" to ")[1].split(" ")[0].replace(",", ""))
    assert kept <= LARGE_INPUT_POINTS
    assert not any(n.startswith("target") for n in res.notes)  # the real-size cloud is left alone
    assert res.found and _rre(res.transformation, gt) < 5
    assert np.linalg.norm(res.transformation[:3, 3] - gt[:3, 3]) < 0.2
