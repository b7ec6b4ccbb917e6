"""gmonet_jax: GMONet point cloud registration in JAX/Flax (pip-only, CPU to multi-GPU)."""

from gmonet_jax._version import __version__

__all__ = ["CloudDescription", "RegistrationResult", "describe", "register", "__version__"]


def __getattr__(name: str):
    """``gmonet_jax.register`` & co. load the API (and JAX) on first use, so ``import gmonet_jax.config`` - what
    every command's ``--help`` needs - stays light."""
    if name in ("CloudDescription", "RegistrationResult", "describe", "register"):
        from gmonet_jax import api  # deferred: JAX and the network load only when the API is used

        return getattr(api, name)
    raise AttributeError(f"module 'gmonet_jax' has no attribute {name!r}")
