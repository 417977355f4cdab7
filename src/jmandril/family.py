"""The environment-family protocol: what training and evaluation need of SpriteWorld,
Houses, or a family of your own (in the spirit of jumanji's `Environment` and gymnax's
`EnvParams`).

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
import numpy as np

from jmandril.config import ENVS, Config
from jmandril.parallel import SlotLoss

# A split on the device: a pytree of arrays with a leading task (or environment) axis.
Split = Any


@dataclasses.dataclass(frozen=True)
class Scoring:
    """How a family's methods adapt to a task's demos and are scored (`evaluate`).

    Attributes:
      val_split, test_splits: the split adaptation is picked on, and those scored.
      metrics: the per-task metrics an adaptation records.
      picks: kind -> the metric (on `val_split`) that picks that kind's step size and
        step count; each metric is reported at its kind's pick (`metric_kind`).
      metric_kind: metric -> kind.
      higher_is_better: whether the picking metrics are maximised (else minimised).
      baselines: the untrained methods evaluated beside trained runs.
      load: (data_dir, split, cfg, limit) -> the split on the device (its first
        `limit` tasks; 0: all).
      max_demos: split -> the most demos a task offers for adaptation.
      rates: (method, cfg) -> the step sizes its adaptation tries (empty: it does not
        adapt; its demos are an input, or it is scored once).
      adapt: (method, cfg, params, data, *, num_demos, lr, score_steps, seed,
        split_index, test_only, resume) -> {metric: [N, K]} after each of `score_steps`
        (K of them; one column for a method that does not adapt). `params` None: from
        scratch. `resume`: a dict kept per step size across validation's step-cap
        doublings; an adaptation may continue from the state it left there, with scores
        bitwise those of starting again, or ignore it.
      references: (data_dir, split, data) -> {name: [N]} reference scores.
      groups: (data) -> {group: [N] bool}: task groups tables also report.
      full_curves: whether meta-test also records the mean of every step (curves): for
        every method (True) or for the methods named (a tuple); the others are scored
        only at the steps their cells read.
      score_grid: (method, cfg) -> the step counts validation scores and picks among
        (None: every step). An adaptation may also return "diverged" [N, K] bool (a
        task hit a non-finite step and kept its last finite parameters).
      default_demos: the demo counts evaluated by default (empty: the most there are).
      extend_edges: where a method's picked step size is the smallest or largest of
        its grid, validation also tries the next one a factor 3 beyond, up to this many
        times per side (0: the grid alone); see `evaluate._extend_at_edges`. A config's
        own `rate_extensions` (>= 0) overrides it.
      step_cap: (method, cfg) -> the most adaptation steps validation scores.
      with_step_cap: (method, cfg, cap) -> cfg with that cap (and, where validation
        scores a grid of step counts, the grid carried on to it), for the config's
        `step_extensions`.
    """

    val_split: str
    test_splits: tuple[str, ...]
    metrics: tuple[str, ...]
    picks: dict[str, str]
    metric_kind: dict[str, str]
    higher_is_better: bool
    baselines: tuple[str, ...]
    load: Callable[..., Split]
    max_demos: Callable[[Split], int]
    rates: Callable[[str, Config], list[float]]
    adapt: Callable[..., dict]
    references: Callable[..., dict]
    groups: Callable[[Split], dict]
    full_curves: bool | tuple[str, ...] = False
    score_grid: Callable[[str, Config], list[int] | None] = lambda method, cfg: None
    default_demos: tuple[int, ...] = ()
    extend_edges: int = 0
    step_cap: Callable[[str, Config], int] = lambda method, cfg: cfg.adapt_steps
    with_step_cap: Callable[[str, Config, int], Config] = (
        lambda method, cfg, cap: cfg.replace(adapt_steps=cap))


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
      scoring: how meta-test adapts and scores (`Scoring`).
      check_data: (data_dir, splits) -> None; reads and checks those splits in full
        (checksum, shapes, dtypes, ranges), so that evaluation refuses a damaged data
        set before any work; raises `io.DataError`.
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
    scoring: Scoring
    check_data: Callable[[str, tuple[str, ...]], None] = lambda data_dir, splits: None


def get(env: str) -> Family:
    """The family of a config's `env`, importing its module only."""
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; choose one of {', '.join(ENVS)}.")
    return importlib.import_module(f"jmandril.envs.{env}.methods").FAMILY


def method_of(methods: dict[str, Any], method, env: str):
    """A family's method value (a NamedTuple of its functions) from its name in the
    family's `methods` registry; a value is returned as it is."""
    if not isinstance(method, str):
        return method
    try:
        return methods[method]
    except KeyError:
        raise ValueError(f"unknown {env} method {method!r}; choose one of "
                         f"{', '.join(methods)}.") from None


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One trained run of `reproduce`: its name (in the results, and its directory),
    its method, config overrides beyond the base config, and the outer rates tuned
    for it (the first seed trains each; every seed uses the best on validation)."""

    name: str
    method: str
    overrides: dict = dataclasses.field(default_factory=dict)
    outer_lrs: tuple[float, ...] = ()


def last_finite(history: dict[str, np.ndarray], metrics) -> dict[str, np.ndarray]:
    """Where a task's reward went non-finite with finite parameters (an overflow that
    the step's own check cannot see: the parameters stay where they are from then on),
    its score is its last finite one, the score of its last finite reward, and the task
    counts as diverged from there; a non-finite step itself is never taken
    (`maml.finite_step`). Scores [N, K] over the K scored step counts; `history` holds
    them by metric and "diverged" [N, K] bool (a step not taken by then)."""
    bad = np.zeros_like(history["diverged"])
    for k in metrics:
        x = history[k]
        finite = np.isfinite(x)
        if finite.all():
            continue
        bad |= ~finite
        # Index of the last finite column at or before each column (-1: none yet).
        last = np.maximum.accumulate(np.where(finite, np.arange(x.shape[1]), -1), axis=1)
        filled = np.take_along_axis(x, np.maximum(last, 0), axis=1)
        history[k] = np.where(last >= 0, filled, np.nan)
    history["diverged"] = history["diverged"] | bad
    return history
