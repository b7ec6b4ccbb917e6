"""Small helpers shared by the solvers (log-domain scaling steps, masking, host-side validation)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

# A large finite negative log-value for masked kernel entries: exp() of it is exactly 0 in float32/64, sums of a
# few of them stay finite, and gradients through it are 0 (never NaN, unlike -inf - -inf).
NEG = -1e30


def safe_log(x: jnp.ndarray) -> jnp.ndarray:
    """log(x) with log(0) -> NEG (finite), NaN-free gradient at 0."""
    pos = x > 0
    return jnp.where(pos, jnp.log(jnp.where(pos, x, 1.0)), NEG)


def lse(x: jnp.ndarray, axis=None) -> jnp.ndarray:
    """logsumexp that stays finite (>= NEG) when every entry is NEG."""
    m = jax.lax.stop_gradient(jnp.max(x, axis=axis, keepdims=True))
    out = jnp.log(jnp.sum(jnp.exp(x - m), axis=axis, keepdims=True)) + m
    return jnp.squeeze(out, axis=axis) if axis is not None else out.reshape(())


def is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_shape(name: str, x, shape: tuple) -> None:
    """Raise ValueError if ``x.shape`` does not match ``shape`` (None entries are free)."""
    s = tuple(np.shape(x))
    if len(s) != len(shape) or any(e is not None and e != a for e, a in zip(shape, s, strict=True)):
        raise ValueError(f"argument {name!r} has shape {s}, expected {tuple('*' if e is None else e for e in shape)}")


def check_costs(problem, batched: bool) -> tuple[tuple, int, int]:
    """Check the shapes every graph-matching problem shares: cost_pq (N, M), cost_p (N, N), cost_q (M, M), with a
    leading batch axis when ``batched``. Returns (batch shape () or (B,), N, M) for the solver's other fields."""
    shp = np.shape(problem.cost_pq)
    if len(shp) != 2 + batched:
        raise ValueError(f"argument 'cost_pq' must have rank {2 + batched}, got shape {shp}")
    b = shp[:1] if batched else ()
    n, m = shp[-2:]
    check_shape("cost_p", problem.cost_p, (*b, n, n))
    check_shape("cost_q", problem.cost_q, (*b, m, m))
    return b, n, m


def check_finite(name: str, x) -> None:
    if is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"argument {name!r} contains NaN or Inf")


def problem_checker(sides: dict[str, str], finite: tuple[str, ...]):
    """A solver's argument check: ``validate(problem, batched)`` runs :func:`check_costs`, then checks each field of
    ``sides`` against its side's length ("n": (N,), "m": (M,), "": one value per problem), then that the fields
    named in ``finite`` hold no NaN or Inf (when concrete)."""

    def validate(problem, batched: bool) -> None:
        b, n, m = check_costs(problem, batched)
        lengths = {"n": (n,), "m": (m,), "": ()}
        for name, side in sides.items():
            check_shape(name, getattr(problem, name), (*b, *lengths[side]))
        for name in finite:
            check_finite(name, getattr(problem, name))

    return validate


BATCH_METHODS = ("auto", "vmap", "map", "split")


def inner_batch_method() -> str:
    """The per-device batching of the default backend: lax.map on CPU, vmap on accelerators (measured:
    docs/benchmarks.md, Solvers - on CPU the (B, N, N) working set of vmap leaves the cache)."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


def resolve_batch_method(method: str, in_jit: bool = False) -> str:
    """"auto" -> "split" across the local devices when there are several (and not inside jit), else the
    backend's inner method; other names pass through (checked)."""
    if method not in BATCH_METHODS:
        raise ValueError(f"argument 'method' must be one of {BATCH_METHODS}, got {method!r}")
    if method == "auto":
        method = "split" if jax.local_device_count() > 1 else inner_batch_method()
    if method == "split" and in_jit:
        method = inner_batch_method()
    return method


def use_cpu_cores(num_devices: int | None = None) -> int:
    """Expose the CPU's cores as ``num_devices`` XLA host devices (default: one per core); returns the count.

    One XLA device runs one computation at a time, and a solve of one N = 256 problem keeps about one core busy,
    so on a multi-core CPU ``solve_batch(method="split")`` needs several host devices to run chunks side by side
    (measured: docs/benchmarks.md, Solvers). Call it right after ``import jax``, before any JAX operation; it is
    the same as ``XLA_FLAGS=--xla_force_host_platform_device_count=N``. When JAX has already started, it changes
    nothing and returns the CPU device count JAX has.
    """
    import os

    n = num_devices or os.cpu_count() or 1
    if n < 1:
        raise ValueError(f"argument 'num_devices' must be >= 1, got {n}")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # backends already initialised: keep what they have
        pass
    try:
        return len(jax.devices("cpu"))
    except RuntimeError:
        return 0


@functools.lru_cache(maxsize=32)
def _split_program(impl, config, inner: str, devices: tuple):
    mesh = Mesh(np.array(devices), ("batch",))
    spec = PartitionSpec("batch")
    # check_vma=False: the solvers build per-device constants (zeros) inside loops; no collectives run here.
    fn = jax.shard_map(lambda b: impl(b, config, inner), mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    return jax.jit(fn), NamedSharding(mesh, spec)


def split_batch(impl, batch, config, inner: str, single=None):
    """``impl(batch, config, inner)`` computed with the batch spread over the backend's local devices.

    ``impl`` is the module's jitted batched solver (``inner`` = "map" or "vmap" over the leading axis, static),
    reused as it is, so no second copy of it is compiled; ``single(problem,
    config)`` the jitted single solve. On CPU (when ``single`` is given) each problem goes to device i mod D as
    one asynchronously dispatched ``single`` call - the loop a user would write, spread over the cores, and no
    extra compilation. Elsewhere each device solves a contiguous chunk (shard_map; the batch is padded to a
    multiple of D by repeating its first problem). The result comes back stacked on the first device, unpadded.
    With one device, or fewer problems than devices, this is one ``impl`` call. Not usable inside jit
    (the training step uses lax.map / vmap directly).
    """
    devices = tuple(jax.local_devices())
    b = jax.tree.leaves(batch)[0].shape[0]
    if len(devices) == 1 or b < len(devices):
        return impl(batch, config, inner)
    if single is not None and jax.default_backend() == "cpu":
        # Measured (docs/benchmarks.md, Solvers): on 2 cores this beats a shard_map of two lax.maps by ~10 %,
        # since a lax.map of solves runs ~15 % slower per problem than separate calls of the same solve.
        host = jax.device_get(batch)
        outs = [single(jax.device_put(jax.tree.map(lambda a, i=i: a[i], host), devices[i % len(devices)]), config)
                for i in range(b)]
        outs = jax.device_put(outs, devices[0])
        return jax.tree.map(lambda *a: jnp.stack(a), *outs)
    pad = (-b) % len(devices)
    if pad:
        batch = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]), batch)
    program, sharding = _split_program(impl, config, inner, devices)
    out = jax.device_put(program(jax.device_put(batch, sharding)), devices[0])
    return jax.tree.map(lambda a: a[:b], out) if pad else out
