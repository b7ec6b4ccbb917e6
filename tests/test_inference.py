"""inference: the persistent compilation cache and the stored executables that spare a user's second process
the network's and LGR's trace, lowering and compile."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# One process: describe and register (LGR) a synthetic pair with the untrained test network; print the cache
# folder in use, the executables read back / compiled and a digest of the results.
_SCRIPT = """
import jax, numpy as np
from gmonet_jax.config import get_config
from gmonet_jax.inference import NetworkDescriber, executables, use_compilation_cache
from gmonet_jax.model import gmonet
from tests.registration.conftest import make_pair
cfg = get_config("test")
src, ref, t = make_pair(0, n=1500)
from gmonet_jax.data.batch import PairSample
sample = PairSample(src=src, ref=ref, transform=t, meta={"index": 0})
describer = NetworkDescriber(gmonet.init_params(jax.random.PRNGKey(0), cfg.model), cfg)
desc = describer(sample)
reg, _, _ = describer.register_lgr(sample)
print("CACHE", use_compilation_cache())
print("EXE", executables().hits, executables().compiled)
print("SUM", float(np.abs(desc.src_feats).sum()), reg.ransac.transform.round(5).tolist())
"""


def _line(out: str, tag: str) -> str:
    return next(line for line in out.splitlines() if line.startswith(tag))


def _run(env_cache: str) -> tuple[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}  # the suite's own cache off
    env.update(GMONET_COMPILATION_CACHE=env_cache)
    out = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout, out.stderr


def test_the_second_process_reads_the_networks_compiled_code_back(tmp_path):
    folder = tmp_path / "xla"
    out, _ = _run(str(folder))
    assert f"CACHE {folder}" in out
    assert _line(out, "EXE") == "EXE 0 2"  # the network and LGR compiled, and stored
    first = sorted(p.relative_to(folder) for p in folder.rglob("*"))
    assert len(list((folder / "executables").glob("*.exe"))) == 2
    assert first, "the first process wrote no compiled code"
    again, _ = _run(str(folder))
    assert _line(again, "EXE") == "EXE 2 0"  # both read back: neither traced nor compiled
    assert _line(again, "SUM") == _line(out, "SUM")  # the same features and LGR estimate
    assert sorted(p.relative_to(folder) for p in folder.rglob("*")) == first  # nothing else compiled either
    off, _ = _run("off")
    assert "CACHE None" in off and _line(off, "EXE") == "EXE 0 2"
    assert _line(off, "SUM") == _line(out, "SUM")


def test_rotation_search_keeps_the_best_turn_and_maps_it_back(monkeypatch):
    """eval.rotation_search: every turned copy goes through network + LGR (stubbed here: an estimate that is
    the turned copy's ground truth, with most inliers on one chosen turn); the kept estimate is that turn's,
    composed back to the original source - transform, matches and rivals."""
    from types import SimpleNamespace

    import numpy as np

    from gmonet_jax import inference
    from gmonet_jax.config import get_config
    from gmonet_jax.data.batch import PairSample
    from gmonet_jax.geometry import apply_transform, rotation_group
    from tests.registration.conftest import make_pair

    src, ref, t = make_pair(0, n=400)
    sample = PairSample(src=src, ref=ref, transform=t, meta={"index": 0})
    cfg = get_config("test")
    best, seen = 7, []
    rival = np.eye(4)
    rival[:3, 3] = [0.5, 0.0, 0.0]

    def fake_lgr(self, samples, config, clouds=None):
        seen.append(len(samples))
        out = []
        for k, s in enumerate(samples):
            pts = s.src[:20].astype(np.float64)
            res = SimpleNamespace(transform=s.transform, num_inliers=100 if k == best else 10 + k, ok=k != 0,
                                  rival=rival, rival_ok=True)
            corr = SimpleNamespace(src=pts, ref=apply_transform(pts, s.transform), weights=np.ones(len(pts)))
            out.append((res, corr, 0.5, 0.25))
        return out

    monkeypatch.setattr(inference.NetworkDescriber, "_lgr", fake_lgr)
    describer = inference.NetworkDescriber({}, cfg)
    (reg, describe_s, lgr_s), = describer.register_lgr_chunk([sample], cfg.eval.replace(rotation_search=24))
    assert seen == [24] and describe_s == 24 * 0.5 and lgr_s == 24 * 0.25
    np.testing.assert_allclose(reg.ransac.transform, t, atol=1e-9)  # the turn's GT composed back: the pair's GT
    np.testing.assert_allclose(reg.src_corr, src[:20], atol=1e-5)  # the matches on the original source
    np.testing.assert_allclose(reg.ref_corr, apply_transform(src[:20].astype(np.float64), t), atol=1e-5)
    assert reg.ransac.num_inliers == 100
    c = src.astype(np.float64).mean(0)
    turn = np.eye(4)
    turn[:3, :3], turn[:3, 3] = rotation_group(24)[best], c - rotation_group(24)[best] @ c
    np.testing.assert_allclose(reg.rivals[0], rival @ turn, atol=1e-9)
    (plain, _, _), = describer.register_lgr_chunk([sample], cfg.eval)  # off: the untouched source alone
    assert seen[-1] == 1 and plain.ransac.num_inliers == 10
