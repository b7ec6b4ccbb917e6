"""The evaluation driver end to end on synthetic pairs (perfect / degenerate providers) and one real pair."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gmonet_jax.config import EvalConfig
from gmonet_jax.data.batch import PairSample
from gmonet_jax.geometry import apply_transform
from gmonet_jax.registration import Description, FPFHDescriber, GtInfoLookup, GtInfoMissingError, evaluate

from .conftest import make_pair

CFG = EvalConfig(samples=(900, 300), ransac_iterations=1000)


def sample(seed, ref_id, src_id, scene="scene_a"):
    src, ref, t = make_pair(seed, n=900)
    return PairSample(src, ref, t, {"scene": scene, "ref_id": ref_id, "src_id": src_id, "benchmark": "3DMatch",
                                    "overlap": 1.0, "index": seed})


def perfect_describe(s: PairSample) -> Description:
    """Features = position in the ref frame: every nearest neighbour is the true partner."""
    src_f = apply_transform(s.src.astype(np.float64), s.transform)
    return Description(s.ref, s.ref, np.ones(len(s.ref)), s.src, src_f, np.ones(len(s.src)))


def write_info(root, scene, pairs, benchmark="3DMatch"):
    d = root / benchmark / scene
    d.mkdir(parents=True, exist_ok=True)
    eye = "\n".join(" ".join(str(float(r == c) * (100 if c < 3 else 50)) for c in range(6)) for r in range(6))
    (d / "gt.info").write_text("".join(f"{i} {j} 60\n{eye}\n" for i, j in pairs))
    return GtInfoLookup(root)


def test_perfect_provider_registers_everything(tmp_path):
    samples = [sample(0, 0, 2), sample(1, 3, 7), sample(2, 4, 5)]  # the last is consecutive: not in RR
    lookup = write_info(tmp_path, "scene_a", [(0, 2), (3, 7), (4, 5)])
    rep = evaluate(samples, perfect_describe, CFG, gt_info=lookup, seeds=(0, 1), progress=False)
    out = rep.to_json()
    assert set(out) >= {"benchmark", "pairs", "results", "FMR", "IR"}
    assert out["pairs"] == 3 and out["counted_pairs"] == 2 and out["benchmark"] == "3DMatch"
    # 900 = every point (a permutation): each sampled src point's true partner is sampled too
    r = out["results"]["900"]
    assert r["RR"] == 1.0 and r["RR_pairs"] == 1.0 and r["RRE"] < 0.1 and r["RTE"] < 0.002
    assert out["IR"] == 1.0 and out["FMR"] == 1.0 and out["IR_FMR_samples"] == 900
    # 300 of 900: partners are mostly not sampled, matches land on the nearest sampled neighbour instead
    r = out["results"]["300"]
    assert r["RR"] == 1.0 and r["RRE"] < 10 and 0.1 < r["IR"] < 1.0
    assert all(p.criterion == "gt.info" for p in rep.records[(900, 0)])
    assert [p.counted for p in rep.records[(900, 0)]] == [True, True, False]
    json.dumps(out)  # serialisable
    assert "RR (%)" in rep.table() and "300" in rep.table()
    assert out["timing_per_pair_s"]["300"]["ransac"] > 0


def test_missing_gt_info_errors_or_falls_back(tmp_path):
    samples = [sample(0, 0, 2), sample(1, 3, 7)]
    lookup = write_info(tmp_path, "scene_a", [(0, 2)])
    with pytest.raises(GtInfoMissingError, match=r"scene_a \(ref 3, src 7\).*no entry for pair \(3, 7\)"):
        evaluate(samples, perfect_describe, CFG, gt_info=lookup, progress=False)
    rep = evaluate(samples, perfect_describe, CFG, gt_info=lookup, on_missing_info="rmse", progress=False)
    assert rep.missing_info == ["scene_a (ref 3, src 7)"]
    crit = [p.criterion for p in rep.records[(900, 0)]]
    assert crit == ["gt.info", "rmse"] and rep.summary(900)["RR"] == 1.0


def test_bad_provider_and_bad_pairs(tmp_path):
    lookup = write_info(tmp_path, "scene_a", [(0, 2)])
    s = sample(0, 0, 2)

    def constant(s):  # identical features: all matches collapse, the mutual filter keeps one
        return Description(s.ref, np.ones((len(s.ref), 4)), np.ones(len(s.ref)), s.src,
                           np.ones((len(s.src), 4)), np.ones(len(s.src)))

    with pytest.raises(ValueError, match="only 1 correspondences survive"):
        evaluate([s], constant, CFG.replace(mutual=True), gt_info=lookup, progress=False)
    with pytest.raises(ValueError, match="must return 6 arrays"):
        evaluate([s], lambda s: (s.ref, s.src), CFG, gt_info=lookup, progress=False)
    with pytest.raises(ValueError, match="src_scores"):
        evaluate([s], lambda s: perfect_describe(s)._replace(src_scores=np.ones(3)), CFG, gt_info=lookup,
                 progress=False)
    nan = s._replace(src=s.src.copy())
    nan.src[3] = np.nan
    with pytest.raises(ValueError, match=r"scene_a \(ref 0, src 2\): src cloud has NaN"):
        evaluate([nan], perfect_describe, CFG, gt_info=lookup, progress=False)
    with pytest.raises(ValueError, match="no pairs"):
        evaluate([], perfect_describe, CFG, gt_info=lookup, progress=False)


def test_kitti_criterion():
    s = sample(0, 0, 1)
    rep = evaluate([s], perfect_describe, CFG.replace(samples=(200,)), criterion="kitti", progress=False)
    assert rep.summary(200)["RR"] == 1.0 and rep.records[(200, 0)][0].criterion == "kitti"


def test_fpfh_provider_on_synthetic_pair():
    src, ref, t = make_pair(4, n=6000)
    s = PairSample(src, ref, t, {"scene": "s", "ref_id": 0, "src_id": 1})
    desc = FPFHDescriber(voxel=0.05)(s)
    assert desc.ref_feats.shape[1] == 33 and np.all(desc.src_scores == 1)
    rep = evaluate([s], FPFHDescriber(voxel=0.05), CFG.replace(samples=(500,)), criterion="kitti", progress=False)
    r = rep.records[(500, 0)][0]
    assert 0.0 <= r.inlier_ratio <= 1.0 and np.isfinite(r.rre)


def test_real_pair_fpfh(real_3dmatch):
    from gmonet_jax.data.sources import NpzPairSource

    root = real_3dmatch / "metadata" / "benchmarks"
    src = NpzPairSource([real_3dmatch / "7-scenes-redkitchen__0__5.npz"])
    pair = src[0]
    pair.meta["benchmark"] = "3DMatch"
    rep = evaluate([pair], FPFHDescriber(0.025), EvalConfig(samples=(5000,)), gt_info=GtInfoLookup(root),
                   progress=False)
    r = rep.records[(5000, 0)][0]
    assert r.criterion == "gt.info" and r.counted
    assert r.success and r.error < 0.2**2  # FPFH registers this 47%-overlap pair with the default protocol


def test_network_description_scores_are_matching_times_overlap():
    from gmonet_jax.registration import network_description

    ref_f = np.array([[1.0, 0.0], [0.0, 1.0]])
    src_f = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])
    d = network_description(np.zeros((2, 3)), ref_f, np.array([0.5, 1.0]), np.ones((3, 3)), src_f,
                            np.array([1.0, 0.2, 0.0]))
    # ref 0 best cosine 1 -> 1.0; ref 1 best cosine 0 -> 0.5. src: 1 -> 1, -1 vs [0,1] cos 0 -> 0.5, [0,-1] -> 0.5
    np.testing.assert_allclose(d.ref_scores, [0.5 * 1.0, 1.0 * 0.5])
    np.testing.assert_allclose(d.src_scores, [1.0, 0.2 * 0.5, 0.0])


class _PerfectLGRDescriber:
    """register_lgr from the perfect network outputs of ``conftest.perfect_outputs`` (GT-coded features): LGR must
    register."""

    def register_lgr(self, s: PairSample, eval_cfg):
        import jax
        import jax.numpy as jnp

        from gmonet_jax.registration.estimators import lgr_registration
        from gmonet_jax.registration.lgr.patches import register_patches
        from tests.registration.conftest import lgr_config, perfect_outputs

        out, batch, _, cfg = perfect_outputs(int(s.meta["index"]))
        config = lgr_config(grouping="patches", num_coarse=32, acceptance_radius=0.1, refinements=5)
        res, corr = register_patches(out, jnp.asarray(batch.patches), jnp.asarray(batch.lengths),
                                     cfg.data.fine_level, config)
        return lgr_registration(*jax.device_get((res, corr))), 0.01, 0.02


def test_lgr_estimator_in_the_harness(tmp_path):
    pairs = [PairSample(*make_pair(seed, n=3000), {"scene": "scene_a", "ref_id": seed, "src_id": seed + 5,
                                                   "benchmark": "3DMatch", "index": seed}) for seed in (0, 1)]
    lookup = write_info(tmp_path, "scene_a", [(0, 5), (1, 6)])
    rep = evaluate(pairs, _PerfectLGRDescriber(), CFG, gt_info=lookup, seeds=(0, 1, 2), estimator="lgr",
                   progress=False)
    js = rep.to_json()
    assert js["estimator"] == "lgr" and list(js["results"]) == ["all"] and js["seeds"] == [0]
    assert js["results"]["all"]["RR"] == 1.0 and js["results"]["all"]["IR"] > 0.5
    assert js["timing"] == {"describe_s_per_pair": 0.01, "estimator_s_per_pair": 0.02}
    assert "all" in rep.table()
    # the RANSAC path reports its medians too; FPFH cannot feed LGR
    rep = evaluate(pairs[:1], perfect_describe, CFG, gt_info=lookup, progress=False)
    t = rep.to_json()["timing"]
    assert t["describe_s_per_pair"] >= 0 and t["estimator_s_per_pair"] > 0
    with pytest.raises(ValueError, match="register_lgr"):
        evaluate(pairs[:1], FPFHDescriber(voxel=0.05), CFG, gt_info=lookup, estimator="lgr", progress=False)


def test_network_describer_register_lgr_runs_on_device():
    """The real describer: network + LGR on a test-preset pair give a finite estimate, timings and matches."""
    import jax

    from gmonet_jax.config import get_config
    from gmonet_jax.inference import NetworkDescriber
    from gmonet_jax.model import gmonet

    cfg = get_config("test")
    params = gmonet.init_params(jax.random.PRNGKey(0), cfg.model)
    s = PairSample(*make_pair(3, n=3000), {"scene": "s", "ref_id": 0, "src_id": 1, "index": 0})
    describer = NetworkDescriber(params, cfg)
    for grouping in ("consistency", "patches", "reference"):  # eval.lgr_grouping picks the groups
        reg, d_s, e_s = describer.register_lgr(s, cfg.eval.replace(lgr_grouping=grouping))
        assert reg.ransac.transform.shape == (4, 4) and np.all(np.isfinite(reg.ransac.transform))
        assert d_s > 0 and e_s > 0 and len(reg.src_corr) == len(reg.ref_corr) == reg.ransac.num_correspondences
        if not reg.ransac.found:
            np.testing.assert_allclose(reg.ransac.transform, np.eye(4))


class _ChunkRecorder(_PerfectLGRDescriber):
    """_PerfectLGRDescriber that also takes chunks, recording their sizes."""

    def __init__(self):
        self.chunks = []

    def register_lgr_chunk(self, samples, eval_cfg):
        self.chunks.append(len(samples))
        return [self.register_lgr(s, eval_cfg) for s in samples]


def test_lgr_harness_goes_in_chunks_with_the_same_results(tmp_path):
    pairs = [PairSample(*make_pair(seed % 2, n=3000), {"scene": "scene_a", "ref_id": seed, "src_id": seed + 5,
                                                       "benchmark": "3DMatch", "index": seed % 2})
             for seed in range(5)]
    lookup = write_info(tmp_path, "scene_a", [(k, k + 5) for k in range(5)])
    reports = {}
    for chunk in (1, 2, 16):
        rec = _ChunkRecorder()
        reports[chunk] = evaluate(pairs, rec, CFG.replace(lgr_chunk=chunk), gt_info=lookup,
                                  estimator="lgr", progress=False).to_json()
        assert rec.chunks == {1: [1] * 5, 2: [2, 2, 1], 16: [5]}[chunk]
    assert reports[1]["per_pair"] == reports[2]["per_pair"] == reports[16]["per_pair"]
    assert reports[1]["pairs"] == 5 and reports[1]["results"]["all"]["RR"] == 1.0
    # a split across processes chunks its own pairs only
    rec = _ChunkRecorder()
    evaluate(pairs, rec, CFG.replace(lgr_chunk=2), gt_info=lookup, estimator="lgr",
             progress=False, split=(1, 2))
    assert rec.chunks == [2]


def test_network_describer_chunk_runs_every_network_call_before_lgr(monkeypatch):
    """register_lgr_chunk: the results of register_lgr pair by pair, with the chunk's network calls first (so the
    network's memory release does not land on LGR's timing)."""
    import jax

    import gmonet_jax.inference as inference
    from gmonet_jax.config import get_config
    from gmonet_jax.model import gmonet

    cfg = get_config("test")
    params = gmonet.init_params(jax.random.PRNGKey(0), cfg.model)
    pairs = [PairSample(*make_pair(seed, n=3000), {"scene": "s", "ref_id": 0, "src_id": 1, "index": seed})
             for seed in (3, 4)]
    describer = inference.NetworkDescriber(params, cfg)
    single = [describer.register_lgr(s) for s in pairs]
    calls = []
    net, exe = inference.NetworkDescriber._device_outputs, inference.executables()
    monkeypatch.setattr(inference.NetworkDescriber, "_device_outputs",
                        lambda self, s, clouds=None: calls.append("network") or net(self, s, clouds))

    def recording(name, fn, args, static=None):  # LGR runs through the process's executables
        if name == "register_lgr":
            calls.append("lgr")
        return exe(name, fn, args, static)

    monkeypatch.setattr(inference, "executables", lambda: recording)
    chunk = describer.register_lgr_chunk(pairs)
    assert calls == ["network", "network", "lgr", "lgr"]
    for (reg, d_s, e_s), (ref, _, _) in zip(chunk, single, strict=True):
        assert d_s > 0 and e_s > 0
        np.testing.assert_array_equal(reg.ransac.transform, ref.ransac.transform)
        np.testing.assert_array_equal(reg.src_corr, ref.src_corr)


def test_counted_pairs_leave_out_consecutive_fragments_under_the_3dmatch_protocol():
    from gmonet_jax.registration.evaluate import counted_pair

    assert not counted_pair(sample(0, 0, 1).meta) and counted_pair(sample(0, 0, 2).meta)
    assert counted_pair(sample(0, 0, 1).meta, criterion="kitti")
    rep = evaluate([sample(0, 0, 1), sample(1, 0, 5)], perfect_describe, CFG.replace(samples=(200,)),
                   on_missing_info="rmse", progress=False)
    assert [r.counted for r in rep.records[(200, 0)]] == [False, True]
