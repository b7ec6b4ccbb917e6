"""executables: compiled executables stored under a key of name, shapes, statics and environment; unreadable
entries are compiled again. (A new process reading them back: tests/test_inference.py.)"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from gmonet_jax.executables import Executables


@partial(jax.jit, static_argnames=("power",))
def _f(x, y, *, power: int):
    return {"p": x**power @ y, "s": jnp.linalg.svd(y)[1]}  # an SVD: LAPACK's kernels in the executable


def test_store_read_back_and_keys(tmp_path):
    x, y = jnp.arange(12.0).reshape(3, 4) / 10, jnp.eye(4) + 0.5
    first = Executables(tmp_path)
    got = first("f", _f, (x, y), {"power": 2})
    # numpy as the oracle (jitting _f the ordinary way here would make the stored executable unloadable in this
    # process: the module docstring; that case is the next test's)
    want = {"p": np.asarray(x) ** 2 @ np.asarray(y), "s": np.linalg.svd(np.asarray(y))[1]}
    np.testing.assert_allclose(got["p"], want["p"], rtol=1e-6)
    assert (first.hits, first.compiled) == (0, 1)
    first("f", _f, (x, y), {"power": 2})  # in memory: no new compile, no read
    assert (first.hits, first.compiled) == (0, 1) and len(list(tmp_path.glob("*.exe"))) == 1

    second = Executables(tmp_path)  # a fresh object reads the stored executable
    np.testing.assert_allclose(second("f", _f, (x, y), {"power": 2})["s"], want["s"], rtol=1e-5)
    assert (second.hits, second.compiled) == (1, 0)
    second("f", _f, (x, y), {"power": 3})  # another static value, another shape, another name: new keys
    second("f", _f, (x[:2], y), {"power": 2})
    second("g", _f, (x, y), {"power": 2})
    assert second.compiled == 3 and len(list(tmp_path.glob("*.exe"))) == 4


def test_an_unreadable_entry_is_compiled_again(tmp_path):
    x, y = jnp.ones((2, 3)), jnp.eye(3)
    Executables(tmp_path)("f", _f, (x, y), {"power": 1})
    (path,) = tmp_path.glob("*.exe")
    path.write_bytes(path.read_bytes()[:100])  # truncated
    again = Executables(tmp_path)
    np.testing.assert_allclose(again("f", _f, (x, y), {"power": 1})["p"], x @ y)
    assert (again.hits, again.compiled) == (0, 1)
    assert len(path.read_bytes()) > 100  # replaced by a whole one
    assert not list(tmp_path.glob(".*.tmp"))


def test_memory_only():
    cache = Executables(None)
    x = jnp.ones((2, 2))
    np.testing.assert_allclose(cache("f", _f, (x, x), {"power": 1})["p"], x @ x)
    assert cache.folder is None and cache.compiled == 1


def test_a_stored_executable_that_cannot_run_is_compiled_again(tmp_path):
    """Jitting the same function the ordinary way first makes the stored executable fail to load its kernels in
    this process (XLA:CPU "Function ... not found"): it is dropped, compiled anew, and the call still returns the
    right result; a fresh object reads the rewritten file."""
    x, y = jnp.ones((2, 3)), jnp.eye(3) * 2.0
    Executables(tmp_path)("f", _g, (x, y), {})
    np.testing.assert_allclose(_g(x, y), np.exp(np.asarray(x)) @ np.asarray(y) * 3.0, rtol=1e-6)  # ordinary jit
    again = Executables(tmp_path)
    np.testing.assert_allclose(again("f", _g, (x, y), {}), np.exp(np.asarray(x)) @ np.asarray(y) * 3.0, rtol=1e-6)
    assert again.hits + again.rejected == 1 and again.compiled == again.rejected  # read back, or rejected + rebuilt
    assert len(list(tmp_path.glob("*.exe"))) == 1


@jax.jit
def _g(x, y):
    return jnp.exp(x) @ y * 3.0


def test_memory_keeps_the_most_recently_used_and_compiles_take_turns(monkeypatch):
    """At most MEMORY_ENTRIES executables stay in memory (the least recently used leave first); compiles from two
    threads at once leave JAX's persistent cache as it was."""
    import threading

    monkeypatch.setattr(Executables, "MEMORY_ENTRIES", 2)
    cache = Executables(None)
    y = jnp.eye(2)
    shapes = [jnp.ones((n, 2)) for n in (1, 2, 3)]
    cache("f", _f, (shapes[0], y), {"power": 1})
    cache("f", _f, (shapes[1], y), {"power": 1})
    cache("f", _f, (shapes[0], y), {"power": 1})  # used again: now the newest
    cache("f", _f, (shapes[2], y), {"power": 1})  # evicts shapes[1]'s
    assert cache.compiled == 3 and len(cache._loaded) == 2
    cache("f", _f, (shapes[0], y), {"power": 1})
    assert cache.compiled == 3
    cache("f", _f, (shapes[1], y), {"power": 1})
    assert cache.compiled == 4
    was = jax.config.jax_enable_compilation_cache
    threads = [threading.Thread(target=lambda p=p: Executables(None)("f", _f, (shapes[0], y), {"power": p}))
               for p in (2, 3, 4, 5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert jax.config.jax_enable_compilation_cache == was
