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
    env.update(GMONET_COMPILATION_CACHE=env_cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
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
