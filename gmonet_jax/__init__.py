"""gmonet_jax: GMONet point cloud registration in JAX/Flax (pip-only, CPU to multi-GPU)."""

__version__ = "0.1.0"
