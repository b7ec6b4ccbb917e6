"""The import rule of experiments/__init__.py: importing a command, or asking for its --help, loads none of the
heavy modules (they are bound with ``experiments.common.lazy`` and load on first use)."""

import pkgutil
import subprocess
import sys
from pathlib import Path

import experiments

REPO = Path(__file__).resolve().parents[2]
COMMANDS = sorted(m.name for m in pkgutil.iter_modules(experiments.__path__))
#: what --help must not load: JAX and what is built on it, the solvers' and the data's dependencies, numpy
HEAVY = ("jax", "flax", "optax", "orbax", "grain", "open3d", "matplotlib", "scipy", "numba", "ot", "ott", "numpy")

_CHECK = """
import contextlib, importlib, io, sys
heavy = {heavy!r}
for name in {names!r}:
    mod = importlib.import_module("experiments." + name)
    main = getattr(mod, "main", None)
    if main is not None:  # the command itself, as python -m runs it
        with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
            main(["--help"])
    loaded = sorted(m for m in heavy if m in sys.modules)
    if loaded:
        print(name, ",".join(loaded))
        for m in [m for m in sys.modules if m.split(".")[0] in heavy]:
            del sys.modules[m]  # each command answers for itself
"""


def test_no_command_loads_a_heavy_module_for_its_help():
    code = _CHECK.format(heavy=HEAVY, names=COMMANDS)
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "", f"--help loaded (command: modules):\n{out.stdout}"
    assert out.returncode == 0, out.stderr[-2000:]


def test_lazy_stands_for_the_module_until_first_use_and_patches_it():
    code = ("import sys; from experiments.common import lazy; j = lazy('json'); sys.modules.pop('json', None)\n"
            "assert 'json' not in sys.modules and 'not imported yet' in repr(j)\n"
            "assert j.dumps([1]) == '[1]' and 'json' in sys.modules and j.loads is sys.modules['json'].loads\n"
            "j.extra = 1; assert sys.modules['json'].extra == 1\n"  # a monkeypatch through the proxy
            "del j.extra; assert not hasattr(sys.modules['json'], 'extra')")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
