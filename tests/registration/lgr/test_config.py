"""LGRConfig: built from EvalConfig's lgr_* fields in one place; sizes static, distances traced."""

import dataclasses

import jax
import jax.numpy as jnp

from gmonet_jax.config import EvalConfig
from gmonet_jax.registration.lgr.config import GROUPINGS, LGRConfig
from tests.registration.conftest import lgr_config


def test_from_eval_reads_every_lgr_field_but_the_harness_chunk():
    lgr_fields = {f.name for f in dataclasses.fields(EvalConfig) if f.name.startswith("lgr_")}
    assert {f"lgr_{f.name}" for f in dataclasses.fields(LGRConfig)} == lgr_fields - {"lgr_chunk"}
    change = {bool: lambda v: not v, int: lambda v: v + 1, float: lambda v: v + 0.5, str: lambda v: v + "x"}
    base = EvalConfig()
    changed = {f.name: change[type(getattr(base, f"lgr_{f.name}"))](getattr(base, f"lgr_{f.name}"))
               for f in dataclasses.fields(LGRConfig)}
    cfg = LGRConfig.from_eval(base.replace(**{f"lgr_{k}": v for k, v in changed.items()}))
    assert {k: getattr(cfg, k) for k in changed} == changed  # each value under its own name
    assert LGRConfig.from_eval(base).grouping in GROUPINGS


def test_distances_are_traced_and_sizes_static():
    """A new acceptance radius or dustbin score runs the same compiled program; a new size compiles anew."""
    cfg = lgr_config()
    assert jax.tree.leaves(cfg) == [cfg.acceptance_radius, cfg.temperature, cfg.ot_alpha, cfg.confidence]
    traces = []

    @jax.jit
    def radius_twice(c: LGRConfig):
        traces.append(c.candidates)
        return 2.0 * c.acceptance_radius

    assert float(radius_twice(cfg)) == float(jnp.float32(0.2))
    assert float(radius_twice(cfg.replace(acceptance_radius=0.6, ot_alpha=0.75))) == float(jnp.float32(1.2))
    assert traces == [2000]
    radius_twice(cfg.replace(candidates=1000))
    assert traces == [2000, 1000]
