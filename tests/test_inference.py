"""inference: the persistent compilation cache that spares a user's second process the network's compile."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# One process: describe a synthetic pair with the untrained test network and print the cache folder in use.
_SCRIPT = """
import jax, numpy as np
from gmonet_jax.config import get_config
from gmonet_jax.inference import NetworkDescriber, use_compilation_cache
from gmonet_jax.model import gmonet
from tests.registration.conftest import make_pair
cfg = get_config("test")
src, ref, t = make_pair(0, n=1500)
from gmonet_jax.data.batch import PairSample
sample = PairSample(src=src, ref=ref, transform=t, meta={"index": 0})
NetworkDescriber(gmonet.init_params(jax.random.PRNGKey(0), cfg.model), cfg)(sample)
print("CACHE", use_compilation_cache())
"""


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
    first = sorted(p.name for p in folder.iterdir())
    assert first, "the first process wrote no compiled code"
    _run(str(folder))
    assert sorted(p.name for p in folder.iterdir()) == first  # every compile of the second was a cache hit
    out, _ = _run("off")
    assert "CACHE None" in out
