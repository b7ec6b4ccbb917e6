"""Command lines: eval_3dmatch on a folder of npz pairs, register on user files; their bad-input errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import eval_3dmatch, register
from gmonet_jax.config import get_config

from .conftest import make_pair

FAST = ["--samples", "400", "--ransac-iterations", "500", "--no-progress", "--fpfh-voxel", "0.05"]


def write_pairs(folder, specs):
    folder.mkdir(parents=True, exist_ok=True)
    for seed, (ref_id, src_id, bench) in enumerate(specs):
        src, ref, t = make_pair(seed, n=4000)
        np.savez(folder / f"scene_a__{ref_id}__{src_id}.npz", src=src, ref=ref, transform=t,
                 benchmark=np.array(bench), overlap=np.array(1.0))


def test_help_mentions_every_option(capsys):
    for mod in (eval_3dmatch, register):
        with pytest.raises(SystemExit) as e:
            mod.main(["--help"])
        assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--checkpoint", "--pairs", "--gt-info-root", "--missing-gt-info", "--json", "--plot", "--out"):
        assert opt in out


def test_eval_on_npz_pairs(tmp_path, capsys):
    write_pairs(tmp_path / "pairs", [(0, 2, "3DMatch"), (1, 5, "3DMatch+3DLoMatch"), (3, 9, "3DLoMatch")])
    (tmp_path / "info").mkdir()
    args = ["--pairs", str(tmp_path / "pairs"), "--gt-info-root", str(tmp_path / "info"), *FAST]
    with pytest.raises(SystemExit, match=r"scene_a__0__2.npz.*gt.info does not exist.*--missing-gt-info rmse"):
        eval_3dmatch.main(args)
    out_json = tmp_path / "r.json"
    result = eval_3dmatch.main([*args, "--missing-gt-info", "rmse", "--seeds", "0,1", "--json", str(out_json)])
    text = capsys.readouterr().out
    assert "RR (%)" in text and "judged by correspondence RMSE" in text
    data = json.loads(out_json.read_text())
    assert data["benchmark"] == "3DMatch" and data["pairs"] == 2 and data["seeds"] == [0, 1]
    assert set(data["results"]["400"]) >= {"RR", "RR_pairs", "RRE", "RTE"}
    assert 0.0 <= data["results"]["400"]["RR"] <= 1.0 and 0.0 <= data["IR"] <= 1.0 and 0.0 <= data["FMR"] <= 1.0
    assert result["pairs"] == 2


def test_eval_rotated_pairs_judged_by_rmse(tmp_path, capsys):
    """--rotate SEED turns every source (seeded) and judges every pair by RMSE, even where gt.info is missing
    (it would belong to the unturned fragment); the JSON says which seed; --est-log is refused beside it."""
    write_pairs(tmp_path / "pairs", [(0, 2, "3DMatch"), (1, 5, "3DMatch")])
    (tmp_path / "info").mkdir()
    args = ["--pairs", str(tmp_path / "pairs"), "--gt-info-root", str(tmp_path / "info"), *FAST]
    out_json = tmp_path / "r.json"
    result = eval_3dmatch.main([*args, "--rotate", "3", "--json", str(out_json)])  # no --missing-gt-info needed
    assert "rotated pairs (--rotate 3)" in capsys.readouterr().out
    assert result["pairs"] == 2 and json.loads(out_json.read_text())["rotate_seed"] == 3
    with pytest.raises(SystemExit, match="drop --rotate or --est-log"):
        eval_3dmatch.main([*args, "--rotate", "3", "--est-log", str(tmp_path / "logs")])


def test_eval_argument_errors(tmp_path):
    with pytest.raises(SystemExit, match="exactly one of --pairs"):
        eval_3dmatch.main(["--no-progress"])
    with pytest.raises(SystemExit, match="needs --checkpoint"):
        eval_3dmatch.main(["--features", "model", "--pairs", str(tmp_path)])
    with pytest.raises(SystemExit, match="no such file"):
        eval_3dmatch.main(["--checkpoint", str(tmp_path / "missing"), "--pairs", str(tmp_path)])
    with pytest.raises(SystemExit, match="unknown preset"):
        eval_3dmatch.main(["--preset", "nope", "--pairs", str(tmp_path)])
    with pytest.raises(SystemExit, match="not available"):
        eval_3dmatch.load_provider_factory("gmonet_jax.registration:no_such_factory")


def test_checkpoint_preset_mismatch_names_parameter():
    a, b = get_config("3dmatch"), get_config("cpu_demo")
    diffs = eval_3dmatch.config_mismatches(a, b)
    assert any(d.startswith("model.init_dim: checkpoint 64 vs preset 32") for d in diffs)
    assert eval_3dmatch.config_mismatches(a, get_config("3dmatch")) == []


def test_register_files(tmp_path, capsys):
    src, ref, t = make_pair(5, n=6000)
    np.save(tmp_path / "src.npy", src)
    np.savetxt(tmp_path / "ref.xyz", ref)
    args = [str(tmp_path / "src.npy"), str(tmp_path / "ref.xyz"), "--fpfh-voxel", "0.05", "--ransac-iterations", "3000",
            "--out", str(tmp_path / "T.txt"), "--plot", str(tmp_path / "ba.png")]
    est = register.main(args)
    out = capsys.readouterr().out
    assert "FPFH baseline (no --checkpoint given)" in out and "transform (src -> ref)" in out
    assert np.allclose(np.loadtxt(tmp_path / "T.txt"), est, atol=1e-6)
    assert (tmp_path / "ba.png").stat().st_size > 10000


def test_register_bad_input(tmp_path):
    src, ref, _ = make_pair(6, n=3000)
    np.save(tmp_path / "mm.npy", src * 1000.0)
    np.save(tmp_path / "ref.npy", ref)
    with pytest.raises(SystemExit, match=r"scale mismatch: SRC is about 1000x .* --src-scale 0.001"):
        register.main([str(tmp_path / "mm.npy"), str(tmp_path / "ref.npy")])
    (tmp_path / "empty.xyz").write_text("")
    with pytest.raises(SystemExit, match="empty.xyz: empty"):
        register.main([str(tmp_path / "empty.xyz"), str(tmp_path / "ref.npy")])
    (tmp_path / "junk.xyz").write_text("1 2 x\n")
    with pytest.raises(SystemExit, match="junk.xyz: unreadable"):
        register.main([str(tmp_path / "junk.xyz"), str(tmp_path / "ref.npy")])
    with pytest.raises(SystemExit, match="not found"):
        register.main([str(tmp_path / "nope.ply"), str(tmp_path / "ref.npy")])
    np.save(tmp_path / "two.npy", ref[:2])
    with pytest.raises(SystemExit, match="two.npy has 2 valid point.*needs at least 10"):
        register.main([str(tmp_path / "two.npy"), str(tmp_path / "ref.npy"), "--ignore-scale-mismatch"])


def test_checkpoint_preset_mismatch_end_to_end(tmp_path):
    from gmonet_jax.checkpoint import export_numpy

    ckpt = export_numpy({"w": np.zeros(3, np.float32)}, get_config("cpu_demo"), tmp_path / "params.npz")
    write_pairs(tmp_path / "pairs", [(0, 2, "3DMatch")])
    args = ["--checkpoint", str(ckpt), "--pairs", str(tmp_path / "pairs"), "--no-progress"]
    with pytest.raises(SystemExit, match=r"does not match --preset 3dmatch:(.|\n)*model.init_dim: checkpoint 32"):
        eval_3dmatch.main([*args, "--preset", "3dmatch"])
    with pytest.raises(SystemExit, match="provider 'gmonet_jax.registration:missing' is not available"):
        eval_3dmatch.main([*args, "--preset", "cpu_demo", "--provider", "gmonet_jax.registration:missing"])


def test_training_only_fields_do_not_count_as_mismatch():
    a = get_config("3dmatch")
    b = a.replace(data=a.data.replace(point_limit=123, augment=False))
    assert eval_3dmatch.config_mismatches(a, b) == []
    c = a.replace(data=a.data.replace(voxel_size=0.03))
    assert eval_3dmatch.config_mismatches(a, c) == ["data.voxel_size: checkpoint 0.025 vs preset 0.03"]


@pytest.mark.slow
def test_eval_on_synthetic_split(tmp_path):
    from experiments import make_synthetic

    root = tmp_path / "synth"
    make_synthetic.main(["--out", str(root), "--scenes", "1", "--val-scenes", "0", "--test-scenes", "1",
                         "--fragments", "8", "--no-progress"])
    result = eval_3dmatch.main(["--data-root", str(root), "--limit", "3", "--samples", "250",
                                "--ransac-iterations", "1000", "--no-progress"])
    assert result["pairs"] == 3 and not result["pairs_without_gt_info"]  # the split writes its own gt.info
    assert {p["criterion"] for p in result["per_pair"]} == {"gt.info"}


def test_eval_bad_pair_files(tmp_path):
    write_pairs(tmp_path / "pairs", [(0, 2, "3DMatch")])
    (tmp_path / "pairs" / "scene_a__3__9.npz").write_bytes(b"not an npz")
    with pytest.raises(SystemExit, match=r"scene_a__3__9.npz: not a readable .npz"):
        eval_3dmatch.main(["--pairs", str(tmp_path / "pairs"), *FAST])
    with pytest.raises(SystemExit, match="npz pair folder not found"):
        eval_3dmatch.main(["--pairs", str(tmp_path / "nothing"), *FAST])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="no <scene>__<ref_id>__<src_id>.npz files"):
        eval_3dmatch.main(["--pairs", str(tmp_path / "empty"), *FAST])


def test_protocol_settings_keep_an_imported_models_estimator():
    """Without --preset the protocol preset's evaluation settings apply, except that an imported GeoTransformer
    model keeps its own lgr_* settings (the reference's estimator and its learned dustbin score)."""
    from experiments.eval_3dmatch import protocol_eval
    from gmonet_jax.config import get_config

    imported = get_config("geotransformer_3dmatch")
    imported = imported.replace(eval=imported.eval.replace(lgr_ot_alpha=0.75, ransac_iterations=7))
    ev = protocol_eval(imported, "3dmatch")
    assert ev.lgr_grouping == "reference" and ev.lgr_ot_alpha == 0.75
    assert ev.ransac_iterations == get_config("3dmatch").eval.ransac_iterations  # the protocol's RANSAC
    assert protocol_eval(get_config("cpu_demo"), "3dmatch") == get_config("3dmatch").eval
