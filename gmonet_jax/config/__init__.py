"""Frozen configuration dataclasses, their rules, the named presets, and their text forms.

One home per concept (``from gmonet_jax.config import X`` serves every name below):

* ``sections``      - the dataclasses (``DataConfig`` ... ``EvalConfig`` and ``Config`` holding them), each field's
  validation rule declared beside it; ``config_differences``, ``with_learned_eval``.
* ``rules``         - how a field declares its rule (``rule(default, check)``) and the common checks.
* ``validation``    - ``check_config`` / ``validate_config``: every field's rule (``FIELD_RULES``, read from the
  fields), then the rules across fields.
* ``presets``       - ``get_config(name)`` / ``PRESETS`` and ``at_voxel``, the one place a preset's lengths derive
  from its input voxel.
* ``serialization`` - ``config_to_dict`` / ``config_from_dict`` (which also reads configs earlier versions wrote).
* ``overrides``     - ``apply_override(cfg, "section.field=value")`` (``--set``) and ``convert_value``.

Importing it loads no JAX: every command's ``--help`` imports it.
"""

from gmonet_jax.config.overrides import apply_override, convert_value
from gmonet_jax.config.presets import (
    INDOOR_RADIUS,
    OUTDOOR_RADIUS,
    PRESETS,
    REFERENCE_FINE_DIM,
    REFERENCE_FINE_LEVEL,
    at_voxel,
    get_config,
)
from gmonet_jax.config.sections import (
    SECTIONS,
    TRAIN_FGMO_EPSILON,
    TRAIN_PGMO_EPSILON,
    Config,
    DataConfig,
    EvalConfig,
    FGMOConfig,
    LossConfig,
    ModelConfig,
    PGMOConfig,
    TrainConfig,
    config_differences,
    with_learned_eval,
)
from gmonet_jax.config.serialization import config_from_dict, config_to_dict
from gmonet_jax.config.validation import FIELD_RULES, check_config, validate_config

__all__ = [
    "FIELD_RULES",
    "INDOOR_RADIUS",
    "OUTDOOR_RADIUS",
    "PRESETS",
    "REFERENCE_FINE_DIM",
    "REFERENCE_FINE_LEVEL",
    "SECTIONS",
    "TRAIN_FGMO_EPSILON",
    "TRAIN_PGMO_EPSILON",
    "Config",
    "DataConfig",
    "EvalConfig",
    "FGMOConfig",
    "LossConfig",
    "ModelConfig",
    "PGMOConfig",
    "TrainConfig",
    "apply_override",
    "at_voxel",
    "check_config",
    "config_differences",
    "config_from_dict",
    "config_to_dict",
    "convert_value",
    "get_config",
    "validate_config",
    "with_learned_eval",
]
