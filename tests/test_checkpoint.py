"""Checkpoint save/restore, best-by-validation, numpy export round trip, and clear errors."""

import os

import jax.numpy as jnp
import numpy as np
import pytest

from gmonet_jax import checkpoint
from gmonet_jax.config import config_to_dict, get_config


def _params():
    return {"encoder": {"conv_0": {"kernel": np.arange(6.0, dtype=np.float32).reshape(2, 3), "bias": np.ones(3)}},
            "head": {"w": np.full((4,), 2.0, np.float32)}}


def test_export_numpy_round_trip(tmp_path):
    cfg = get_config("test").replace(name="exported")
    path = checkpoint.export_numpy(_params(), cfg, tmp_path / "p.npz")
    params, cfg2 = checkpoint.load_numpy(path)
    assert cfg2 == cfg
    np.testing.assert_array_equal(params["encoder"]["conv_0"]["kernel"], _params()["encoder"]["conv_0"]["kernel"])
    assert set(checkpoint.flatten_params(params)) == {"encoder/conv_0/kernel", "encoder/conv_0/bias", "head/w"}
    # No temporary files are left next to the export.
    assert [p.name for p in tmp_path.iterdir()] == ["p.npz"]


def test_load_numpy_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        checkpoint.load_numpy(tmp_path / "missing.npz")
    np.savez(tmp_path / "plain.npz", a=np.zeros(2))
    with pytest.raises(ValueError, match="no embedded config"):
        checkpoint.load_numpy(tmp_path / "plain.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        checkpoint.load_numpy(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match=".npz"):
        checkpoint.export_numpy(_params(), get_config("test"), tmp_path / "x.txt")


def test_checkpointer_latest_and_best(tmp_path):
    cfg = get_config("test")
    ck = checkpoint.Checkpointer(tmp_path, max_to_keep=2, best_mode="max")
    state = {"step": jnp.array(0), "params": {"w": jnp.zeros(3)}}
    for step, score in [(1, 0.2), (2, 0.9), (3, 0.5)]:
        s = {"step": jnp.array(step), "params": {"w": jnp.full(3, float(step))}}
        meta = {"config": config_to_dict(cfg), "epoch": step}
        ck.save(step, s, meta)
        ck.save_best(step, s, meta, score)
    ck.wait()
    assert ck.latest.all_steps() == [2, 3]
    restored, meta = ck.restore_latest(state)
    assert int(restored["step"]) == 3 and meta["epoch"] == 3
    ck.close()
    params, cfg2, meta2 = checkpoint.load_checkpoint_params(tmp_path)  # prefers best
    np.testing.assert_array_equal(params["w"], np.full(3, 2.0))
    assert cfg2 == cfg and meta2["epoch"] == 2


@pytest.mark.parametrize("which", ["save", "save_best"])
def test_ctrl_c_inside_a_save_lands_the_step_then_interrupts(tmp_path, monkeypatch, which):
    """SIGINT while orbax is inside ``save``: the step still lands whole, then KeyboardInterrupt follows (the CI
    failure: an interrupt mid-save let ``close`` shut the executors the save's threads still needed)."""
    import signal

    ck = checkpoint.Checkpointer(tmp_path, max_to_keep=2)
    manager = ck.latest if which == "save" else ck.best
    real_save = manager.save

    def interrupted_save(*a, **kw):
        os.kill(os.getpid(), signal.SIGINT)  # delivered at once to this (the main) thread
        return real_save(*a, **kw)

    monkeypatch.setattr(manager, "save", interrupted_save)
    # Python's own handler, as in a command run from a terminal (a suite started in the background of a
    # non-interactive shell inherits SIGINT ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        s = {"step": jnp.array(4), "params": {"w": jnp.full(3, 4.0)}}
        with pytest.raises(KeyboardInterrupt):
            if which == "save":
                ck.save(4, s, {"epoch": 0})
            else:
                ck.save_best(4, s, {"epoch": 0}, 0.5)
        ck.close()
        assert manager.all_steps() == [4]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)


def test_load_checkpoint_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="no orbax checkpoint"):
        checkpoint.load_checkpoint_params(tmp_path)


def test_checkpoint_written_on_two_devices_loads_on_one(tmp_path):
    """Inference restores against this process's devices: a state saved replicated over 2 devices (a data-parallel
    run, or a GPU box) loads in a 1-device process."""
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    save = textwrap.dedent(f"""
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax, jax.numpy as jnp, numpy as np
        from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
        from gmonet_jax import checkpoint
        from gmonet_jax.config import config_to_dict, get_config
        assert len(jax.devices()) == 2
        mesh = Mesh(np.array(jax.devices()), ("data",))
        state = {{"step": jnp.array(3), "params": {{"w": jnp.arange(8.0), "blocks": [{{"a": jnp.ones((4, 2))}}]}}}}
        state = jax.device_put(state, NamedSharding(mesh, P()))
        ck = checkpoint.Checkpointer({str(tmp_path)!r})
        ck.save(3, state, {{"config": config_to_dict(get_config("test")), "step": 3}})
        ck.close()
    """)
    load = textwrap.dedent(f"""
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
        import jax
        from gmonet_jax import checkpoint
        assert len(jax.devices()) == 1
        params, cfg, meta = checkpoint.load_checkpoint_params({str(tmp_path)!r})
        assert float(params["w"].sum()) == 28.0 and isinstance(params["blocks"], list) and meta["step"] == 3
        print("ok")
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    for code in (save, load):
        out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True,
                             timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok")


def test_failed_restore_collects_its_abandoned_coroutines_quietly(recwarn):
    # orbax leaves a never-awaited coroutine in a reference cycle when a restore fails part-way; collected later
    # it warns (an error under -W error, which CI uses) in whatever test or code runs then.
    import gc
    import sys

    async def _get_array_metadatas():
        return None

    cycle = {"coro": _get_array_metadatas()}
    cycle["self"] = cycle
    del cycle
    seen, hook = [], sys.unraisablehook
    sys.unraisablehook = seen.append
    try:
        checkpoint._collect_abandoned_restore()
        gc.collect()  # nothing is left for a later collection
    finally:
        sys.unraisablehook = hook
    assert not seen and not [w for w in recwarn if "never awaited" in str(w.message)]

    # what is collected later still is dropped by the restore's hook; anything else passes through
    passed = []
    filtered = checkpoint._drop_closed_loop_noise(passed.append)

    class U:
        def __init__(self, exc):
            self.exc_value = exc

    filtered(U(RuntimeWarning("coroutine 'Store._get_array_metadatas' was never awaited")))
    filtered(U(RuntimeError("Event loop is closed")))
    other = U(RuntimeWarning("something else"))
    filtered(other)
    assert passed == [other]


# --- a tampered export is refused, naming the array or field (issue #34) --------------------------------------------
def _rewrite(path, **changes):
    """The export at ``path`` with arrays replaced (``name=array``) or the config edited (``config=fn(dict)``)."""
    import json

    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    if "config" in changes:
        meta = json.loads(str(arrays[checkpoint.CONFIG_KEY]))
        changes.pop("config")(meta["config"])
        arrays[checkpoint.CONFIG_KEY] = np.array(json.dumps(meta))
    arrays.update({k.replace("__", "/"): v for k, v in changes.items()})
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("dtype", [np.float16, np.int32, np.int64, np.bool_, np.complex64, np.uint8])
def test_load_numpy_refuses_weights_that_are_not_float32(tmp_path, dtype):
    path = checkpoint.export_numpy(_params(), get_config("test"), tmp_path / "p.npz")
    _rewrite(path, head__w=np.full((4,), 2, dtype))
    with pytest.raises(checkpoint.InputError, match=rf"p.npz: array 'head/w' has dtype {np.dtype(dtype)} "
                                                    r"\(shape \(4,\)\).*float32"):
        checkpoint.load_numpy(path)


def test_load_numpy_casts_float64_weights(tmp_path):
    """export_numpy writes the network's float32 params; a float64 array (e.g. numpy-built params) is cast, as
    JAX would compute it anyway."""
    path = checkpoint.export_numpy(_params(), get_config("test"), tmp_path / "p.npz")
    _rewrite(path, head__w=np.full((4,), 0.1, np.float64))
    params, _ = checkpoint.load_numpy(path)
    assert params["head"]["w"].dtype == np.float32 and params["encoder"]["conv_0"]["bias"].dtype == np.float32
    np.testing.assert_array_equal(params["head"]["w"], np.full((4,), 0.1, np.float32))


def _set(section, field, value):
    return lambda c: c[section].__setitem__(field, value)


@pytest.mark.parametrize("edit, match", [
    (_set("data", "voxel_size", "0.025"), r"data.voxel_size = '0.025': expected float"),
    (_set("data", "voxel_size", -1.0), r"data.voxel_size = -1.0: must be > 0"),
    (_set("data", "augment", "yes"), r"data.augment = 'yes': expected bool"),
    (_set("data", "num_stages", 3.5), r"data.num_stages = 3.5: expected int"),
    (_set("data", "num_stages", True), r"data.num_stages = True: expected int"),
    (_set("data", "neighbor_limits", [16, "16", 16]), r"data.neighbor_limits = \(16, '16', 16\): expected "
                                                       r"tuple\[int, \.\.\.\]"),
    (_set("model", "layout", "torch"), r"model.layout = 'torch': must be one of"),
    (_set("model", "kernel_points", [[[0, 0, "x"]]]), r"model.kernel_points = .*: expected tuple"),
    (_set("eval", "ransac_distance", None), r"eval.ransac_distance = None: expected float"),
    (_set("train", "learning_rate", float("nan")), r"train.learning_rate = nan: expected float"),
    (lambda c: c.__setitem__("name", 7), r"name = 7: expected str"),
    (_set("model", "num_stages", 5), r"model.num_stages = 5 and data.num_stages = 3 must be equal"),
    (_set("model", "no_such_field", 1), r"unreadable embedded config .*unknown config fields \['no_such_field'\]"),
    (lambda c: c.__setitem__("data", 5), r"unreadable embedded config"),
])
def test_load_numpy_refuses_a_tampered_config(tmp_path, edit, match):
    path = checkpoint.export_numpy(_params(), get_config("test"), tmp_path / "p.npz")
    _rewrite(path, config=edit)
    with pytest.raises(checkpoint.InputError, match=match) as e:
        checkpoint.load_numpy(path)
    assert str(path) in str(e.value)
