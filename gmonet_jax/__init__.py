"""gmonet_jax: GMONet point cloud registration in JAX/Flax (pip-only, CPU to multi-GPU)."""

__version__ = "0.1.0"

from gmonet_jax.api import CloudDescription, RegistrationResult, describe, register  # noqa: E402

__all__ = ["CloudDescription", "RegistrationResult", "describe", "register", "__version__"]
