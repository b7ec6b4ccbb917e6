"""GMONet feature network: KPConv backbone, geometric transformer, overlap heads (``gmonet.apply``)."""

from gmonet_jax.model.gmonet import Outputs, apply, init, param_count

__all__ = ["Outputs", "apply", "init", "param_count"]
