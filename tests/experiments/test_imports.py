"""The commands answer --help without loading JAX (experiments/__init__.py: heavy imports are deferred)."""

import pkgutil
import subprocess
import sys
from pathlib import Path

import experiments

REPO = Path(__file__).resolve().parents[2]


def test_every_command_answers_help_without_loading_jax():
    names = sorted(m.name for m in pkgutil.iter_modules(experiments.__path__))
    code = (
        "import contextlib, importlib, io, sys\n"
        f"for name in {names!r}:\n"
        "    mod = importlib.import_module('experiments.' + name)\n"
        "    main = getattr(mod, 'main', None)\n"
        "    if main is not None:  # the command itself, as python -m runs it\n"
        "        with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        "            main(['--help'])\n"
        "heavy = sorted(m for m in ('jax', 'open3d', 'matplotlib', 'flax', 'optax') if m in sys.modules)\n"
        "print(','.join(heavy))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "", f"--help loaded {out.stdout.strip()}"
