"""The environment-family protocol: what training needs of SpriteWorld, Houses, or a
family of your own (in the spirit of jumanji's `Environment` and gymnax's `EnvParams`).

A family module (`jmandril.envs.spriteworld.methods`, `jmandril.envs.houses.methods`)
exports `FAMILY`, a `Family` of pure functions over its own data types. `train`
drives any of them; `get(env)` imports only the family asked for.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from typing import Any

import chex
import jax

from jmandril.config import ENVS, Config
from jmandril.parallel import SlotLoss

# A split on the device: a pytree of arrays with a leading task (or environment) axis.
Split = Any


@dataclasses.dataclass(frozen=True)
class Family:
    """An environment family, as training sees it.

    Attributes:
      name: the config's `env`.
      methods: the methods `train` trains (the others adapt per task at evaluation).
      val_key: the metrics key of the validation score, lower is better.
      default_data: the data directory used when none is given.
      read_manifest: data_dir -> manifest dict; raises `io.DataError` on a bad set.
      load_train_strata: (data_dir, cfg, mesh) -> this process's [B, K, ...] strata.
      load_val: (data_dir, cfg) -> the validation split on the device.
      init_params: (method, cfg, key) -> Glorot-initialised parameters.
      slot_loss: (method, cfg) -> `parallel.SlotLoss`: loss(params, key, stratum, slot),
        one meta-batch slot's loss, its task drawn inside `jit` from its stratum.
      validate: (method, cfg, params, val) -> the validation score (lower is better).
    """

    name: str
    methods: tuple[str, ...]
    val_key: str
    default_data: str
    read_manifest: Callable[[str], dict]
    load_train_strata: Callable[[str, Config, Any], Split]
    load_val: Callable[[str, Config], Split]
    init_params: Callable[[str, Config, jax.Array], chex.ArrayTree]
    slot_loss: Callable[[str, Config], SlotLoss]
    validate: Callable[[str, Config, chex.ArrayTree, Split], float]


def get(env: str) -> Family:
    """The family of a config's `env`, importing its module only."""
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; choose one of {', '.join(ENVS)}.")
    return importlib.import_module(f"jmandril.envs.{env}.methods").FAMILY
