"""gmonet_jax.reference.weights: GeoTransformer's state_dict as our config and params, and the refusals of a
state_dict of another layout or with a tensor of the wrong rank (also through experiments.import_geotransformer).
The fixture tests skip when ../shared/reference is absent."""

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
from gmonet_jax.torch_checkpoint import TensorInfo
from tests.reference.conftest import FIXTURES, reference_folder


def test_omitted_biases_cancel_on_the_fixture():
    """Biases our model leaves out (before a one-channel-per-group GroupNorm; the key projection, which only
    shifts each softmax row) change nothing when put back with the reference's values."""
    folder = reference_folder(FIXTURES[0])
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
    return dict(np.load(reference_folder(name) / "state_dict.npz"))


def test_converter_refuses_another_layout():
    preset = get_config("geotransformer_3dmatch")
    with pytest.raises(InputError, match=r"'backbone.encoder5_1.KPConv.weights' says the backbone has 5 stages"):
        R.import_state_dict(_state_dict(FIXTURES[1]), preset)
    sd = _state_dict(FIXTURES[0])
    meta = json.loads((reference_folder(FIXTURES[0]) / "meta.json").read_text())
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

    folder = reference_folder(FIXTURES[0])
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

    folder = reference_folder(FIXTURES[0])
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
    monkeypatch.setattr(inference, "executables", lambda: lambda name, fn, args, static: "outputs")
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
