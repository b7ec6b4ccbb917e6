"""Number-for-number equivalence with the PyTorch reference (GeoTransformer) on the shared fixtures, and the
state_dict converter. Skips when ../shared/reference is absent."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax import reference as R
from gmonet_jax.config import get_config
from gmonet_jax.errors import InputError
from gmonet_jax.paths import shared_data_dir
from gmonet_jax.torch_checkpoint import TensorInfo

FIXTURES = ("geotransformer_3dmatch_small", "geotransformer_kitti_small")


def _folder(name: str) -> Path:
    shared = shared_data_dir()
    folder = shared.parent / "reference" / name if shared is not None else None
    if folder is None or not (folder / "snapshot.pth.tar").is_file():
        pytest.skip(f"shared reference fixture {name} not present")
    return folder


@pytest.fixture(scope="module", params=FIXTURES)
def comparison(request):
    folder = _folder(request.param)
    return folder, R.compare_folder(folder)


def test_every_tap_matches_the_reference(comparison):
    _, result = comparison
    expected = {"backbone.encoder1_1", "backbone.encoder4_3", "backbone.decoder2", "transformer.0", "transformer.1",
                "embedding_ref_rows16", "embedding_src_rows16", "out.ref_feats_c", "out.src_feats_f"}
    assert expected <= set(result["taps"])
    for name, v in result["taps"].items():
        assert v["rel"] < 1e-4, (name, v)
    assert result["max_rel"] < 1e-5  # float32 gives ~1e-6


def test_our_pyramid_equals_the_reference(comparison):
    _, result = comparison
    for level in result["pipeline"]["levels"]:
        assert level["max_point_error_rel"] <= 1e-6, level
        for kind in ("neighbors", "subsampling", "upsampling"):
            if kind in level:
                rows = level[kind]
                assert rows["other"] == 0, (level["level"], kind, rows)
                assert rows["tied"] <= 0.01 * (rows["equal"] + rows["tied"]), (level["level"], kind, rows)


def test_gt_patch_overlaps_and_coarse_matching(comparison):
    _, result = comparison
    g = result["gt_node_corr"]
    # our definition in the reference's float32 arithmetic reproduces its list exactly
    ra = g["reference_arithmetic"]
    assert ra["ok"] and ra["common"] == ra["pairs"] == g["reference"] and ra["max_overlap_error"] <= 1e-6, ra
    assert g["common"] == g["reference"] and g["ok"], g
    assert g["differing"] <= 0.02 * g["reference"], g  # only pairs at float32 ties of the reference's arithmetic
    assert result["coarse_matching"]["ok"], result["coarse_matching"]
    assert result["ok"]


def test_fine_matching_and_lgr_match_the_reference(comparison):
    """The reference layout's fine matching (log-domain OT with dustbin, mutual top-k with a confidence
    threshold) and count-scored LGR on the fixture's own patches: the log assignment, the selected
    correspondences and the estimated transform equal the reference's taps."""
    _, result = comparison
    f = result["fine_matching"]
    assert f["log_assignment"]["rel"] < 1e-5
    assert f["jaccard"] >= 0.99  # ties in the top-k may swap a few
    if "corr_scores" in f:
        assert f["corr_scores"]["rel"] < 1e-5 and f["ref_corr_points"]["rel"] < 1e-6
    assert f["lgr_ok"] and f["estimated_transform"]["rel"] < 1e-3
    assert result["checks"]["fine_matching"]


def test_device_estimator_matches_the_reference_from_our_outputs(comparison):
    """``eval.lgr_grouping = "reference"`` (registration.lgr.register_reference) from our network's outputs on the
    reference's pyramid, with our patches of it: the reference's correspondences and estimated transform (its
    settings read off meta.json); through our own pipeline it is reported."""
    _, result = comparison
    r = result["registration"]
    assert r["lgr_ok"] and r["jaccard"] >= 0.98 and r["estimated_transform"]["rel"] < 1e-3, r
    assert r["correspondences"] > 0 and result["checks"]["registration"]
    assert "estimated_transform" in result["pipeline"]["registration"]


def test_omitted_biases_cancel_on_the_fixture():
    """Biases our model leaves out (before a one-channel-per-group GroupNorm; the key projection, which only
    shifts each softmax row) change nothing when put back with the reference's values."""
    folder = _folder(FIXTURES[0])
    sd = dict(np.load(folder / "state_dict.npz"))
    meta = json.loads((folder / "meta.json").read_text())
    inputs = dict(np.load(folder / "inputs.npz"))
    cfg, params, report = R.import_state_dict(sd, R.preset_from_meta(meta, inputs))
    assert any("GroupNorm" in why for why in report.unused.values())
    with_bias = jax.tree.map(lambda a: a, params)
    added = 0
    for name, why in report.unused.items():
        if name.endswith(".KPConv.bias") and "GroupNorm" in why:
            from gmonet_jax.model.backbone import layer_names, reference_block_name

            ours = {reference_block_name(n): n for n in layer_names(cfg.model)}[name.split(".")[1]]
            with_bias["encoder"][ours]["kpconv"]["b"] = sd[name]
            added += 1
        if name.endswith("proj_k.bias"):
            i = int(name.split(".")[3])
            with_bias["transformer"]["blocks"][i]["k"]["b"] = sd[name]
            added += 1
    assert added >= 4
    batch = jax.tree.map(jnp.asarray, R.batch_from_stacked(inputs, cfg.model.num_stages))
    from gmonet_jax.model import gmonet

    run = jax.jit(lambda p: gmonet.apply(p, batch, cfg.model).coarse_feats)
    a, b = np.asarray(run(jax.tree.map(jnp.asarray, params))), np.asarray(run(jax.tree.map(jnp.asarray, with_bias)))
    assert np.max(np.abs(a - b)) < 1e-5


def _state_dict(name):
    return dict(np.load(_folder(name) / "state_dict.npz"))


def test_converter_refuses_another_layout():
    preset = get_config("geotransformer_3dmatch")
    with pytest.raises(InputError, match=r"'backbone.encoder5_1.KPConv.weights' says the backbone has 5 stages"):
        R.import_state_dict(_state_dict(FIXTURES[1]), preset)
    sd = _state_dict(FIXTURES[0])
    meta = json.loads((_folder(FIXTURES[0]) / "meta.json").read_text())
    small = R.preset_from_meta(meta)
    broken = dict(sd)
    del broken["transformer.transformer.layers.2.attention.attention.proj_v.weight"]
    with pytest.raises(InputError, match="missing tensor 'transformer.transformer.layers.2.attention.attention.proj_v"):
        R.import_state_dict(broken, small)
    broken = dict(sd, **{"backbone.encoder2_2.unary1.mlp.weight": np.zeros((16, 31), np.float32)})
    with pytest.raises(InputError, match=r"'backbone.encoder2_2.unary1.mlp.weight' has shape \(16, 31\)"):
        R.import_state_dict(broken, small)
    broken = dict(sd, **{"backbone.encoder9_9.extra.weight": np.zeros(3, np.float32)})
    with pytest.raises(InputError, match="unexpected tensor 'backbone.encoder9_9.extra.weight'"):
        R.import_state_dict(broken, small)


def test_import_into_gmonet_layout_keeps_encoder_and_transformer():
    from gmonet_jax.model import gmonet

    folder = _folder(FIXTURES[0])
    meta = json.loads((folder / "meta.json").read_text())
    preset = R.preset_from_meta(meta).replace(model=R.preset_from_meta(meta).model.replace(layout="gmonet"))
    sd = _state_dict(FIXTURES[0])
    cfg, params, report = R.import_state_dict(sd, preset, layout="gmonet")
    assert cfg.model.layout == "gmonet" and report.fresh == ["coarse_overlap", "decoder"]
    assert all("decoder" in why for name, why in report.unused.items() if name.startswith("backbone.decoder"))
    expected = jax.eval_shape(lambda: gmonet.init_params(jax.random.PRNGKey(0), cfg.model))
    assert jax.tree.structure(expected) == jax.tree.structure(params)
    np.testing.assert_array_equal(params["encoder"]["res3_2"]["unary2"]["linear"]["w"],
                                  sd["backbone.encoder4_3.unary2.mlp.weight"].T)


def test_import_command_evaluates_end_to_end(tmp_path, capsys, real_3dmatch):
    from experiments import eval_3dmatch, import_geotransformer

    folder = _folder(FIXTURES[0])
    out = tmp_path / "gt.npz"
    assert import_geotransformer.main([str(folder / "snapshot.pth.tar"), str(out), "--set", "model.group_norm=8"]) == 0
    text = capsys.readouterr().out
    assert "layout 'geotransformer'" in text and "--preset checkpoint" in text and "optimal_transport.alpha" in text
    # no --preset: the checkpoint brings its own model config, the protocol is 3DMatch's
    result = eval_3dmatch.main(["--checkpoint", str(out), "--pairs", str(real_3dmatch),
                                "--limit", "1", "--samples", "250", "--ransac-iterations", "2000", "--no-progress",
                                "--missing-gt-info", "rmse", "--json", str(tmp_path / "eval.json")])
    assert (tmp_path / "eval.json").is_file()
    assert result["benchmark"] == "3DMatch" and "250" in json.dumps(result)
    # --estimator lgr: the reference's estimator on device (the import's own lgr settings, no --preset)
    lgr = eval_3dmatch.main(["--checkpoint", str(out), "--pairs", str(real_3dmatch), "--limit", "1", "--no-progress",
                             "--missing-gt-info", "rmse", "--estimator", "lgr"])
    assert lgr["estimator"] == "lgr" and lgr["timing"]["estimator_s_per_pair"] > 0
    assert len(lgr["per_pair"][0]["transform"]) == 4 and lgr["per_pair"][0]["inlier_ratio"] >= 0


@pytest.mark.parametrize("preset", ["geotransformer_3dmatch", "geotransformer_kitti"])
def test_full_width_state_dict_imports_into_its_preset(preset):
    """A state_dict with the released models' key names and shapes (random values) imports into the preset with
    no config difference, and the imported params are its tensors (torch Linear weights transposed)."""
    from experiments.eval_3dmatch import config_mismatches

    cfg = get_config(preset)
    sd = R.synthetic_state_dict(cfg, seed=1)
    assert len(sd) == (269 if preset.endswith("3dmatch") else 316)  # the released 3DMatch model has 269 tensors
    sd["optimal_transport.alpha"] = np.asarray(0.75, np.float32)
    imported, params, report = R.import_state_dict(sd, cfg)
    assert config_mismatches(imported, cfg) == []
    # the learned dustbin score travels in the config, for the reference's estimator
    assert imported.eval.lgr_ot_alpha == 0.75 and imported.eval.lgr_grouping == "reference"
    assert imported.eval.lgr_topk == (3 if preset.endswith("3dmatch") else 2)
    assert len(report.mapped) + len(report.unused) == len(sd) and not report.fresh
    np.testing.assert_array_equal(params["transformer"]["blocks"][1]["v"]["w"],
                                  sd["transformer.transformer.layers.1.attention.attention.proj_v.weight"].T)
    np.testing.assert_array_equal(np.asarray(imported.model.kernel_points[3]),
                                  sd["backbone.encoder2_2.KPConv.kernel_points"].astype(np.float64))


def test_a_folder_missing_a_file_is_named(tmp_path):
    (tmp_path / "snapshot.pth.tar").write_bytes(b"")
    (tmp_path / "inputs.npz").write_bytes(b"")
    with pytest.raises(InputError, match=r"no taps\.npz \(a reference folder holds snapshot\.pth\.tar, inputs\.npz"):
        R.compare_folder(tmp_path)


# --- hostile and incomplete input (issue #34) -------------------------------------------------------------------------
def _narrow(preset: str) -> tuple:
    """(preset with group_norm 4, a GeoTransformer state_dict of that layout at a few channels per layer)."""
    base = get_config(preset)
    channels = tuple(16 * 2**i for i in range(base.model.num_stages))
    m = base.model.replace(init_dim=8, encoder_channels=channels, transformer_input_dim=channels[-1], hidden_dim=32,
                           output_dim=32, fine_dim=32, group_norm=4)
    return base.replace(model=base.model.replace(group_norm=4)), R.synthetic_state_dict(base.replace(model=m),
                                                                                        fast=True)


# every tensor the config inference reads, and a shape of the wrong rank for it
_WRONG_RANK = [("backbone.encoder1_1.KPConv.weights", lambda a: a.reshape(a.shape[0], -1), 3),
               ("backbone.encoder1_2.unary2.mlp.weight", np.ravel, 2),
               ("backbone.encoder3_3.unary2.mlp.weight", lambda a: a[None], 2),
               ("transformer.in_proj.weight", np.ravel, 2),
               ("transformer.out_proj.weight", lambda a: a.reshape(-1, 2, a.shape[1] // 2), 2),
               ("backbone.decoder2.mlp.weight", np.ravel, 2),
               ("backbone.encoder2_1.KPConv.kernel_points", np.ravel, 2),
               ("transformer.transformer.layers.1.attention.attention.proj_q.weight", np.ravel, 2),
               ("backbone.encoder1_1.norm.norm.weight", lambda a: a[:, None], 1),
               ("optimal_transport.alpha", lambda a: np.full(3, a), 0)]


@pytest.mark.parametrize("name, reshape, rank", _WRONG_RANK, ids=[n for n, _, _ in _WRONG_RANK])
def test_a_tensor_of_the_wrong_rank_is_named(name, reshape, rank):
    preset, sd = _narrow("geotransformer_3dmatch")
    sd[name] = reshape(sd[name])
    shape = re.escape(str(sd[name].shape))
    with pytest.raises(InputError, match=rf"ckpt.pth: tensor '{re.escape(name)}' has shape {shape} \(rank "
                                         rf"{sd[name].ndim}\); a GeoTransformer .* has rank {rank}"):
        R.import_state_dict(sd, preset, source="ckpt.pth")
    with pytest.raises(InputError, match=re.escape(name)):  # also on shapes alone, before a tensor is read
        R.check_state_dict_shapes({k: TensorInfo(v.shape, v.dtype, v.nbytes) for k, v in sd.items()})


def test_kernel_points_need_three_columns():
    preset, sd = _narrow("geotransformer_3dmatch")
    sd["backbone.encoder2_1.KPConv.kernel_points"] = sd["backbone.encoder2_1.KPConv.kernel_points"][:, :2]
    with pytest.raises(InputError, match=r"'backbone.encoder2_1.KPConv.kernel_points' has shape \(15, 2\)"):
        R.import_state_dict(sd, preset)


def _write_checkpoint(path: Path, sd: dict) -> Path:
    from tests.test_torch_checkpoint import tensor, write_zip

    return write_zip(path, {"epoch": 0, "model": {k: tensor(np.asarray(v), "FloatStorage") for k, v in sd.items()}})


def test_import_command_names_a_wrong_rank_tensor(tmp_path, capsys):
    from experiments import import_geotransformer

    _, sd = _narrow("geotransformer_3dmatch")
    sd["transformer.in_proj.weight"] = sd["transformer.in_proj.weight"].ravel()
    ckpt = _write_checkpoint(tmp_path / "wrong_rank.pth.tar", sd)
    with pytest.raises(SystemExit) as e:
        import_geotransformer.main([str(ckpt), str(tmp_path / "out.npz"), "--set", "model.group_norm=4"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and str(ckpt) in lines[0], err
    assert "'transformer.in_proj.weight' has shape (4096,) (rank 1)" in lines[0] and "has rank 2" in lines[0]
    assert not (tmp_path / "out.npz").exists()


def test_import_command_refuses_a_foreign_file_before_reading_it(tmp_path, capsys):
    """A file whose tensors are no GeoTransformer ones - here a zip bomb within the default cap - is refused on its
    names, before any storage is inflated; --max-gib lowers the cap below it."""
    import tracemalloc

    from experiments import import_geotransformer
    from tests.test_torch_checkpoint import _bomb

    bomb = _bomb(tmp_path / "bomb.pth.tar", 2**28, 2**30)
    for extra, needle in (([], "not a GeoTransformer state_dict"), (["--max-gib", "0.5"], "above the cap")):
        tracemalloc.start()
        with pytest.raises(SystemExit) as e:
            import_geotransformer.main([str(bomb), str(tmp_path / "out.npz"), *extra])
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        err = capsys.readouterr().err
        assert e.value.code == 2 and needle in err and str(bomb) in err, err
        assert peak < 100 * 2**20, peak


def test_kitti_import_leaves_limits_to_calibration(tmp_path, capsys):
    """The KITTI model's neighbour limits are calibrated, not published: the export keeps them empty, loads (the
    config validation admits empty limits) and says the network calibrates them."""
    from experiments import import_geotransformer
    from gmonet_jax.checkpoint import load_numpy

    _, sd = _narrow("geotransformer_kitti")
    ckpt = _write_checkpoint(tmp_path / "kitti.pth.tar", sd)
    out = tmp_path / "kitti.npz"
    assert import_geotransformer.main([str(ckpt), str(out), "--set", "model.group_norm=4"]) == 0
    assert "calibrates them on the first pair it describes" in capsys.readouterr().out
    params, cfg = load_numpy(out)
    assert cfg.data.neighbor_limits == () and cfg.model.num_stages == 5


def test_empty_neighbor_limits_are_calibrated_on_the_first_pair(monkeypatch, caplog):
    """The describer (``register``, ``gmonet_jax.register``, the harness) calibrates empty limits on the first
    pair's clouds, logs it once and keeps them; the pyramid is built instead of refused (network stubbed)."""
    import logging

    from gmonet_jax import inference
    from gmonet_jax.data.batch import PairSample
    from gmonet_jax.data.pyramid import calibrate_neighbor_limits
    from tests.registration.conftest import make_pair

    cfg = get_config("test")
    cfg = cfg.replace(data=cfg.data.replace(neighbor_limits=()))
    monkeypatch.setattr(inference, "_apply", lambda params, batch, config: "outputs")
    describer = inference.NetworkDescriber({}, cfg)
    pairs = [PairSample(*make_pair(seed, n=800), {"scene": "s", "ref_id": 0, "src_id": 1, "index": seed})
             for seed in (1, 2)]
    with caplog.at_level(logging.INFO, logger="gmonet_jax.inference"):
        for s in pairs:
            out, batch = describer._device_outputs(s)
            assert out == "outputs"
    want = calibrate_neighbor_limits(pairs[:1], cfg.data)
    assert describer.cfg.data.neighbor_limits == want and len(want) == 3
    assert [b.shape[-1] for b in batch.neighbors] == list(want)
    lines = [r.getMessage() for r in caplog.records if "neighbor_limits" in r.getMessage()]
    assert len(lines) == 1 and str(list(want)) in lines[0] and "calibrated on the first pair" in lines[0]


def test_pyramid_message_does_not_ask_for_python():
    from gmonet_jax.data.pyramid import build_pyramid

    cfg = get_config("kitti_tiny").data.replace(neighbor_limits=())
    with pytest.raises(InputError, match="data.neighbor_limits has 0 entries") as e:
        build_pyramid(np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32), cfg)
    assert "--set data.neighbor_limits=" in str(e.value) and "replace(" not in str(e.value)


@pytest.mark.slow
def test_register_with_empty_neighbor_limits(tmp_path):
    """End to end, with the network: ``gmonet_jax.register`` on an export whose config has empty limits."""
    from gmonet_jax import register
    from gmonet_jax.checkpoint import export_numpy
    from gmonet_jax.model import gmonet
    from tests.registration.conftest import make_pair

    cfg = get_config("test")
    cfg = cfg.replace(data=cfg.data.replace(neighbor_limits=()))
    shapes = jax.eval_shape(lambda: gmonet.init_params(jax.random.PRNGKey(0), cfg.model))
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda leaf: rng.uniform(-0.2, 0.2, leaf.shape).astype(np.float32), shapes)
    npz = export_numpy(params, cfg, tmp_path / "empty_limits.npz")
    src, ref, _ = make_pair(3, n=1000)
    result = register(src, ref, checkpoint=npz, iterations=1000)
    assert result.transformation.shape == (4, 4)


def _fixture_copy(tmp_path: Path, name: str) -> Path:
    """The reference folder's four required files (links, nothing is written into ../shared), no state_dict.npz."""
    folder = _folder(name)
    for f in ("snapshot.pth.tar", "inputs.npz", "taps.npz", "meta.json"):
        (tmp_path / f).symlink_to(folder / f)
    return tmp_path


def test_a_folder_without_state_dict_npz_reads_the_snapshot(tmp_path):
    folder = _fixture_copy(tmp_path, FIXTURES[0])
    with np.load(_folder(FIXTURES[0]) / "state_dict.npz") as z:
        want = float(z["optimal_transport.alpha"])
    assert R._fixture_alpha(folder) == want == R._fixture_alpha(_folder(FIXTURES[0]))


@pytest.mark.slow
def test_fine_matching_without_state_dict_npz(tmp_path):
    folder = _fixture_copy(tmp_path, FIXTURES[0])
    f = R.compare_fine_matching(folder)
    assert f["log_assignment"]["rel"] < 1e-5 and f["lgr_ok"]
