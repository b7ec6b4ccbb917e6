"""experiments.bench_reference: its error paths answer before torch is imported (run here, without torch); the
reference model builds at full width where torch and a GeoTransformer checkout are present (skipped otherwise:
``$GEOTRANSFORMER_CHECKOUT`` or ~/ref/GeoTransformer; the benchmark itself is never run by a test)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import bench_reference

REPO = Path(__file__).resolve().parents[2]


def _no_torch():
    raise AssertionError("torch was imported before the checks")


def test_a_missing_checkout_is_named_before_torch_is_imported(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_reference, "import_torch", _no_torch)
    missing = tmp_path / "no-such-checkout"
    with pytest.raises(SystemExit) as e:
        bench_reference.main(["--geotransformer", str(missing), "--repeats", "1"])
    assert str(missing) in str(e.value) and "no such directory" in str(e.value)


def test_a_folder_that_is_no_checkout_and_missing_inputs_are_named(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_reference, "import_torch", _no_torch)
    with pytest.raises(SystemExit, match="not a GeoTransformer checkout"):
        bench_reference.main(["--geotransformer", str(tmp_path)])
    exp = tmp_path / "experiments" / bench_reference.EXPERIMENT
    exp.mkdir(parents=True)
    (tmp_path / "geotransformer").mkdir()
    for f in (tmp_path / "geotransformer" / "__init__.py", exp / "config.py", exp / "model.py"):
        f.write_text("")
    with pytest.raises(SystemExit, match="no such file"):
        bench_reference.main(["--geotransformer", str(tmp_path), "--inputs", str(tmp_path / "none.npz")])


@pytest.mark.skipif(importlib.util.find_spec("torch") is not None, reason="torch is installed here")
def test_without_torch_the_error_says_so(tmp_path):
    exp = tmp_path / "experiments" / bench_reference.EXPERIMENT
    exp.mkdir(parents=True)
    (tmp_path / "geotransformer").mkdir()
    for f in (tmp_path / "geotransformer" / "__init__.py", exp / "config.py", exp / "model.py"):
        f.write_text("")
    inputs = tmp_path / "inputs.npz"
    inputs.write_bytes(b"")
    with pytest.raises(SystemExit, match="torch is not importable"):
        bench_reference.main(["--geotransformer", str(tmp_path), "--inputs", str(inputs)])


def _checkout() -> Path:
    root = Path(os.environ.get("GEOTRANSFORMER_CHECKOUT", Path.home() / "ref" / "GeoTransformer"))
    if not (root / "experiments" / bench_reference.EXPERIMENT / "model.py").is_file():
        pytest.skip(f"no GeoTransformer checkout at {root} (set GEOTRANSFORMER_CHECKOUT)")
    return root


_BUILD = """
import json, sys
from pathlib import Path
import numpy as np
from experiments import bench_reference as br
root = Path(sys.argv[1])
torch = br.import_torch()
config_mod, model_mod, _ = br.import_reference(root, br.check_checkout(root), torch)
model, cfg = br.build_model(config_mod, model_mod, 7351, torch, np)
out = {"params": sum(p.numel() for p in model.parameters())}
try:
    sys.modules["geotransformer.ext"].radius_neighbors()
except RuntimeError as e:
    out["stub"] = str(e)
inputs = br.default_inputs()
if inputs.is_file():
    data = br.load_data_dict(inputs, torch, np)
    out["levels"] = {k: len(data[k]) for k in br.LEVEL_KEYS}
    out["index_dtypes"] = sorted({str(t.dtype) for k in ("neighbors", "subsampling", "upsampling") for t in data[k]})
    out["features"] = list(data["features"].shape)
print(json.dumps(out))
"""


def test_b_the_reference_model_builds_at_full_width():
    pytest.importorskip("torch")
    root = _checkout()
    run = subprocess.run([sys.executable, "-c", _BUILD, str(root)], cwd=REPO, capture_output=True, text=True,
                         timeout=300)  # a subprocess: the reference's imports and sys.path stay out of this one
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["params"] == 9_829_377
    assert "was called" in out["stub"]
    if "levels" in out:
        assert out["levels"] == {"points": 4, "lengths": 4, "neighbors": 4, "subsampling": 3, "upsampling": 3}
        assert out["index_dtypes"] == ["torch.int64"] and out["features"][1] == 1
