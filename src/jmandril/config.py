"""Typed training configs: JSON files shipped in `jmandril/configs/`, checked before
anything runs (no JAX is imported here).

A config has the keys every environment reads at its top level and one section for
its environment's own keys, "spriteworld" or "houses" (the other section is
rejected). Unknown keys and values of the wrong type are rejected by name.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from importlib import resources
from pathlib import Path

ENVS = ("spriteworld", "houses")
# The methods `train` trains, per env (the others adapt per task at evaluation).
TRAINED = {"spriteworld": ("mandril", "pretrain", "democond", "lstm", "democond_paper",
                           "lstm_paper"),
           "houses": ("mandril", "pretrain")}
# Keys that only meta-test evaluation reads: a finished run is reused when they change.
EVAL_ONLY = ("adapt_lrs", "scratch_lrs", "scratch_score_steps", "adapt_steps", "scratch_steps",
             "scratch_lr", "exclude_diverged", "rate_extensions", "step_extensions")
# Keys that only `reproduce` reads (which runs to make), per section too.
REPRODUCE_ONLY = ("seeds", "tune_inner_lrs", "tune_inner_steps", "tune_outer_lrs",
                  "baseline_outer_lrs", "tune_rung_steps")
SECTION_REPRODUCE_ONLY = {"spriteworld": ("cond_outer_lrs", "paper_conditional")}
# Section keys that only meta-test evaluation reads (the Houses imitation baselines).
SECTION_EVAL_ONLY = {"houses": ("momentum", "bc_lr", "bc_lrs", "bc_steps", "dagger_steps")}
D_TR = ("demos", "expert", "expert_starts")
D_TEST = ("same_env", "other_env", "other_env_demos")
TASK_MAPS = ("auto", "unroll", "vmap", "map")  # parallel.TASK_MAPS; config sits below it
# Knobs that were tried, not adopted and removed (docs/ablations.md): a stored run that
# used one cannot be rebuilt by this version.
REMOVED = {"param_ema": 0.0, "layer_scales": False, "layer_scale_lr": 0.0,
           "equivariant": False, "augment": "none", "input_norm": "unit",
           "outer_schedule": "constant"}


class ConfigError(ValueError):
    """A config that cannot be used: unknown keys, wrong types or bad values."""


@dataclasses.dataclass(frozen=True)
class SpriteWorldConfig:
    """SpriteWorld's own keys.

    widths: channels of the reward CNN's four hidden convolutions (Table 2: 256, 128,
      64, 64).
    d_tr: MandRIL's inner loss: "demos" (sampled demos of the training environment),
      "expert" (its cached exact expert visitations, from the whole start
      distribution) or "expert_starts" (the expert's exact visitations from the
      start states of `train_demos` sampled demos).
    train_demos_max: with d_tr "demos", each task's D_tr holds a number of demos drawn
      uniformly from [train_demos, train_demos_max] (0: always train_demos).
    d_test: "same_env" (other demos of the training environment, disjoint from D_tr),
      "other_env" (the cached expert visitations of the task's second environment:
      the same units at new positions, as meta-test is scored) or "other_env_demos"
      (the paper's: the second environment's sampled demos, all that are stored).
    lstm_hidden, lstm_embedding: the LSTM-conditional baseline's sizes.
    cond_embedding: the conditional baselines' task embedding (FiLM input) size.
    cond_demos: [min, max] demos the conditional baselines see per training task,
      drawn uniformly, so that they learn to use more.
    cond_outer_lrs: outer rates `reproduce` tries for the conditional baselines at
      its first seed, keeping the one with the best meta-val score for every seed
      (empty: outer_lr).
    paper_conditional: whether `reproduce` also trains the appendix's literal
      conditional models, "democond_paper" and "lstm_paper" (the demos' map, or an
      LSTM's map of their positions, as an input channel; protocol v2).
    val_demos: the demo counts whose mean meta-val EVD is the validation score of every
      trained method (empty: protocol v1's, `train_demos` for MandRIL and pre-training,
      the ends of `cond_demos` for the conditional models).
    """

    widths: tuple[int, int, int, int] = (256, 128, 64, 64)
    d_tr: str = "demos"
    train_demos_max: int = 0
    d_test: str = "other_env"
    lstm_hidden: int = 128
    lstm_embedding: int = 64
    cond_embedding: int = 64
    cond_demos: tuple[int, int] = (1, 20)
    cond_outer_lrs: tuple[float, ...] = ()
    val_demos: tuple[int, ...] = ()
    paper_conditional: bool = False


@dataclasses.dataclass(frozen=True)
class HousesConfig:
    """Houses' own keys: per-task IRL's SGD momentum; BC's and DAgger's Adam rate (or
    the rates `bc_lrs` tried on validation, each method picking its own with its step
    count, at most bc_steps, DAgger's bc_steps + demos x dagger_steps), BC's steps, and
    the steps after each DAgger round."""

    momentum: float = 0.9
    bc_lr: float = 1e-3
    bc_lrs: tuple[float, ...] = ()
    bc_steps: int = 100
    dagger_steps: int = 20


@dataclasses.dataclass(frozen=True)
class Config:
    """Hyper-parameters of a training run and its evaluation (Table 2 names in brackets).

    task_map: how tasks are batched, in a meta-batch and at meta-test adaptation
      (`parallel.map_tasks`): "unroll", "vmap" or "map"; "auto" (the default) picks
      by backend: unrolled chunks on XLA:CPU, vmap on a GPU (`parallel.resolve_layout`).
    task_chunk: tasks per compiled call, in training (slots per device) and at
      meta-test adaptation; 0: the whole batch (or split) at once.
    adapt_lrs, scratch_lrs: meta-test adaptation step sizes tried on validation, each
      method and demo count picking its own (with its step count); empty: inner_lr
      (SGD) / scratch_lr.
    scratch_score_steps: the step counts (<= scratch_steps) at which learning from
      scratch is scored on validation, to pick its count; empty: every step.
    seeds: the training seeds `reproduce` runs, fixed before any run (empty: seed).
    patience: stop training once the best validation score is this many steps old (0:
      train all meta_steps); the best checkpoint is kept either way.
    exclude_diverged: protocol v1's rule 3: a step size at which some validation task's
      adaptation diverged is not picked (false: every step size is eligible, a diverged
      task counting with its last finite score).
    rate_extensions, step_extensions: where a pick lies at its step-size grid's edge, the
      rate a factor 3 beyond is validated too, at most `rate_extensions` times per side
      (-1: the family's default, `Scoring.extend_edges`); where it lies at the step cap,
      the cap doubles, at most `step_extensions` times.
    tune_inner_lrs, tune_inner_steps, tune_outer_lrs: MandRIL's tuning grid (protocol
      v2, `jmandril.tuning`): beta x inner steps x outer rate, tried at the first seed by
      successive halving, its first rung `tune_rung_steps` long (empty: not tuned).
    baseline_outer_lrs: the outer rates tuned the same way for pre-training and the
      conditional models (empty: not tuned).
    """

    description: str = ""
    env: str = "spriteworld"
    batch_size: int = 16
    meta_steps: int = 1000
    outer_lr: float = 1e-4  # alpha
    inner_lr: float = 1e-3  # beta
    inner_steps: int = 1
    l2: float = 0.0
    clip_norm: float = 0.0  # clip the outer gradient's global norm (0: no clipping)
    first_order: bool = False
    train_demos: int = 1
    adapt_steps: int = 20
    scratch_lr: float = 1e-3
    scratch_steps: int = 20
    adapt_lrs: tuple[float, ...] = ()
    scratch_lrs: tuple[float, ...] = ()
    scratch_score_steps: tuple[int, ...] = ()
    eval_every: int = 100
    val_tasks: int = 32
    checkpoint_every: int = 100
    task_map: str = "auto"
    task_chunk: int = 0
    seed: int = 0
    seeds: tuple[int, ...] = ()
    patience: int = 0
    exclude_diverged: bool = True
    rate_extensions: int = -1
    step_extensions: int = 0
    tune_inner_lrs: tuple[float, ...] = ()
    tune_inner_steps: tuple[int, ...] = ()
    tune_outer_lrs: tuple[float, ...] = ()
    baseline_outer_lrs: tuple[float, ...] = ()
    tune_rung_steps: int = 500
    spriteworld: SpriteWorldConfig = SpriteWorldConfig()
    houses: HousesConfig = HousesConfig()

    def __post_init__(self):
        problems = _check_types(self, "")
        if problems:  # values are only checked once the types are right
            raise ConfigError("bad config: " + "; ".join(problems) + ".")
        problems = _check_values(self)
        if problems:
            raise ConfigError("bad config: " + "; ".join(problems) + ".")

    @property
    def section(self) -> SpriteWorldConfig | HousesConfig:
        """The environment's own section."""
        return getattr(self, self.env)

    def to_json(self) -> dict:
        """The config as JSON data, with only its environment's section."""
        out = dataclasses.asdict(self)
        out.pop("houses" if self.env == "spriteworld" else "spriteworld")
        return out

    @property
    def train_seeds(self) -> tuple[int, ...]:
        """The seeds `reproduce` trains: `seeds`, else (seed,)."""
        return self.seeds or (self.seed,)

    def replace(self, **changes) -> Config:
        return dataclasses.replace(self, **changes)


_PLURAL = {int: "ints", float: "numbers", bool: "booleans", str: "strings"}


def _type_name(tp) -> str:
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        inner = _PLURAL.get(args[0], "values")
        return f"a list of {inner}" if args[-1] is Ellipsis else f"a list of {len(args)} {inner}"
    return {int: "an int", float: "a number", bool: "true or false", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp)))


def _is(value, tp) -> bool:
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, tuple):
            return False
        if args[-1] is Ellipsis:
            return all(_is(v, args[0]) for v in value)
        return len(value) == len(args) and all(_is(v, a) for v, a in zip(value, args, strict=True))
    return isinstance(value, tp)


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)  # the annotations are strings (`__future__`)


def _check_types(obj, prefix: str) -> list[str]:
    out = []
    for name, tp in _hints(type(obj)).items():
        value = getattr(obj, name)
        if dataclasses.is_dataclass(tp):
            out += (_check_types(value, f"{prefix}{name}.") if isinstance(value, tp)
                    else [f"{prefix}{name} must be a section (a JSON object)"])
        elif not _is(value, tp):
            shown = list(value) if isinstance(value, tuple) else value
            out.append(f"{prefix}{name} must be {_type_name(tp)}, got {shown!r}")
    return out


def _check_values(c: Config) -> list[str]:
    out = []
    for name in ("batch_size", "meta_steps", "inner_steps", "train_demos", "eval_every",
                 "val_tasks", "checkpoint_every", "adapt_steps", "scratch_steps"):
        if getattr(c, name) < 1:
            out.append(f"{name} must be >= 1, got {getattr(c, name)}")
    for name in ("outer_lr", "inner_lr", "scratch_lr"):
        if not 0 < getattr(c, name) < math.inf:
            out.append(f"{name} must be a finite number > 0, got {getattr(c, name)}")
    for name in ("clip_norm", "l2"):
        if not 0 <= getattr(c, name) < math.inf:
            out.append(f"{name} must be a finite number >= 0, got {getattr(c, name)}")
    for name in ("adapt_lrs", "scratch_lrs", "tune_inner_lrs", "tune_outer_lrs",
                 "baseline_outer_lrs"):
        if bad_step_sizes(getattr(c, name)):
            out.append(f"{name} must be distinct finite step sizes > 0, "
                       f"got {list(getattr(c, name))}")
    steps = list(c.scratch_score_steps)
    if steps and (steps != sorted(set(steps)) or steps[0] < 0 or steps[-1] > c.scratch_steps):
        out.append(f"scratch_score_steps must be increasing step counts in [0, scratch_steps "
                   f"= {c.scratch_steps}], got {steps}")
    if any(k < 1 for k in c.tune_inner_steps) or len(set(c.tune_inner_steps)) != len(
            c.tune_inner_steps):
        out.append(f"tune_inner_steps must be distinct ints >= 1, got {list(c.tune_inner_steps)}")
    if c.tune_rung_steps < 1:
        out.append(f"tune_rung_steps must be >= 1, got {c.tune_rung_steps}")
    if c.patience < 0:
        out.append(f"patience must be an int >= 0, got {c.patience}")
    if c.rate_extensions < -1:
        out.append(f"rate_extensions must be -1 (the family's) or an int >= 0, got "
                   f"{c.rate_extensions}")
    if c.step_extensions < 0:
        out.append(f"step_extensions must be an int >= 0, got {c.step_extensions}")
    if c.seed < 0:
        out.append(f"seed must be an int >= 0, got {c.seed}")
    if len(set(c.seeds)) != len(c.seeds) or any(s < 0 for s in c.seeds):
        out.append(f"seeds must be distinct ints >= 0, got {list(c.seeds)}")
    if c.env not in ENVS:
        out.append(f"env must be one of {', '.join(map(repr, ENVS))}, got {c.env!r}")
    if c.task_map not in TASK_MAPS:
        out.append(f"task_map must be one of {', '.join(map(repr, TASK_MAPS))}, "
                   f"got {c.task_map!r}")
    if c.task_chunk < 0 or (c.task_chunk and c.batch_size % c.task_chunk):
        out.append(f"task_chunk ({c.task_chunk}) must divide batch_size ({c.batch_size}), "
                   "or be 0")
    sw, hs = c.spriteworld, c.houses
    if any(w < 1 for w in sw.widths):
        out.append(f"spriteworld.widths must be 4 positive ints, got {list(sw.widths)}")
    if sw.d_tr not in D_TR:
        out.append(f"spriteworld.d_tr must be one of {', '.join(map(repr, D_TR))}, "
                   f"got {sw.d_tr!r}")
    if sw.d_test not in D_TEST:
        out.append(f"spriteworld.d_test must be one of {', '.join(map(repr, D_TEST))}, "
                   f"got {sw.d_test!r}")
    if sw.train_demos_max and sw.train_demos_max < c.train_demos:
        out.append(f"spriteworld.train_demos_max ({sw.train_demos_max}) must be 0 or >= "
                   f"train_demos ({c.train_demos})")
    if not 1 <= sw.cond_demos[0] <= sw.cond_demos[1]:
        out.append(f"spriteworld.cond_demos must be [min, max] with 1 <= min <= max, got "
                   f"{list(sw.cond_demos)}")
    if bad_step_sizes(sw.cond_outer_lrs):
        out.append(f"spriteworld.cond_outer_lrs must be distinct finite step sizes > 0, "
                   f"got {list(sw.cond_outer_lrs)}")
    if any(n < 1 for n in sw.val_demos) or len(set(sw.val_demos)) != len(sw.val_demos):
        out.append(f"spriteworld.val_demos must be distinct ints >= 1, got {list(sw.val_demos)}")
    for name in ("lstm_hidden", "lstm_embedding", "cond_embedding"):
        if getattr(sw, name) < 1:
            out.append(f"spriteworld.{name} must be >= 1, got {getattr(sw, name)}")
    if not 0 <= hs.momentum < 1:
        out.append(f"houses.momentum must be in [0, 1), got {hs.momentum}")
    if not 0 < hs.bc_lr < math.inf:
        out.append(f"houses.bc_lr must be a finite number > 0, got {hs.bc_lr}")
    if bad_step_sizes(hs.bc_lrs):
        out.append(f"houses.bc_lrs must be distinct finite step sizes > 0, got {list(hs.bc_lrs)}")
    for name in ("bc_steps", "dagger_steps"):
        if getattr(hs, name) < 1:
            out.append(f"houses.{name} must be >= 1, got {getattr(hs, name)}")
    return out


def bad_step_sizes(rates) -> bool:
    """Whether a step-size grid holds a non-number, a size <= 0, NaN or inf, or a repeat."""
    return (not all(isinstance(r, (int, float)) and not isinstance(r, bool)
                    and 0 < r < math.inf for r in rates) or len(set(rates)) != len(rates))


def _tuples(x):
    """JSON lists become tuples (the dataclasses' sequence type), recursively."""
    return tuple(_tuples(v) for v in x) if isinstance(x, list) else x


def _section(cls, raw, name: str, source: str):
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: {name} must be a section (a JSON object), got {raw!r}.")
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ConfigError(f"{source}: unknown keys {[f'{name}.{k}' for k in unknown]}; "
                          f"{name} takes {known}.")
    return cls(**{k: _tuples(v) for k, v in raw.items()})


def _from_flat(raw: dict, source: str) -> dict:
    """Reads a config written before sections existed (older run.json files)."""
    raw = dict(raw)
    used = {k: raw.pop(k) for k in list(raw) if k in REMOVED}
    changed = sorted(k for k, v in used.items() if v != REMOVED[k])
    if changed:
        raise ConfigError(f"{source} sets {changed}, removed from jmandril (see "
                          "docs/ablations.md); that run cannot be rebuilt by this version.")
    env = raw.get("env", "spriteworld")
    for name, cls in (("spriteworld", SpriteWorldConfig), ("houses", HousesConfig)):
        moved = {f.name: raw.pop(f.name) for f in dataclasses.fields(cls) if f.name in raw}
        if name == env:
            raw[name] = moved
    return raw


def from_dict(raw: dict, *, source: str = "config") -> Config:
    """Builds a Config from JSON data, rejecting unknown keys and wrong types by name."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: a config is a JSON object of keys, got "
                          f"{type(raw).__name__}.")
    sections = {"spriteworld", "houses"}
    flat = {f.name for cls in (SpriteWorldConfig, HousesConfig) for f in dataclasses.fields(cls)}
    if not sections & set(raw) and (flat | set(REMOVED)) & set(raw):
        raw = _from_flat(raw, source)
    known = [f.name for f in dataclasses.fields(Config)]
    unknown = sorted(set(raw) - set(known))
    if unknown:
        hint = [f"{s}.{k}" for k in unknown for s in sections
                if k in {f.name for f in dataclasses.fields(
                    SpriteWorldConfig if s == "spriteworld" else HousesConfig)}]
        raise ConfigError(f"{source}: unknown keys {unknown}"
                          + (f" (section keys are written {hint})" if hint else "")
                          + f"; valid keys are {known}.")
    env = raw.get("env", "spriteworld")
    other = "houses" if env == "spriteworld" else "spriteworld"
    if other in raw and env in ENVS:
        raise ConfigError(f"{source}: section {other!r} is for env {other!r}, and this config's "
                          f"env is {env!r}; remove it.")
    kw = {k: _tuples(v) for k, v in raw.items() if k not in sections}
    if "spriteworld" in raw:
        kw["spriteworld"] = _section(SpriteWorldConfig, raw["spriteworld"], "spriteworld", source)
    if "houses" in raw:
        kw["houses"] = _section(HousesConfig, raw["houses"], "houses", source)
    try:
        return Config(**kw)
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None


def parse_overrides(items: list[str] | None) -> dict:
    """Parses ["KEY=VALUE", ...] (VALUE as JSON, else a string) into overrides.

    A section's key is written SECTION.KEY, e.g. "spriteworld.widths=[8,8,4,4]".
    """
    out: dict = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}.")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        if parsed is None:  # load() reads None as "not given": it would be ignored
            raise ConfigError(f"--set {key}=null gives {key} no value; give one (the config "
                              "file's value is used when --set is left out).")
        section, dot, name = key.partition(".")
        if dot:
            out.setdefault(section, {})
            if not isinstance(out[section], dict):
                raise ConfigError(f"--set gives {section} twice, once whole and once by key.")
            out[section][name] = parsed
        else:
            out[key] = parsed
    return out


def config_dir() -> Path:
    """The shipped configs' directory (package data: works from an installed wheel)."""
    return Path(str(resources.files("jmandril") / "configs"))


def available() -> list[str]:
    return sorted(p.stem for p in config_dir().glob("*.json"))


def load(name_or_path: str, **overrides) -> Config:
    """Loads a shipped config by name ("cpu", "paper", ...) or a JSON file by path.

    Overrides of None are ignored; a section override (a dict) updates that section's
    keys.
    """
    path = Path(name_or_path)
    if not path.suffix:
        path = config_dir() / f"{name_or_path}.json"
    if not path.is_file():
        raise ConfigError(f"unknown config {name_or_path!r}; choose one of {available()} or "
                          "give a JSON path.")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path} is not valid JSON: {err}.") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read {path}: {err}.") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: a config is a JSON object of keys, got "
                          f"{type(raw).__name__}.")
    given = sorted(k for k, v in overrides.items() if v is not None)
    for key, value in overrides.items():
        if value is None:
            continue
        if isinstance(value, dict) and isinstance(raw.get(key, {}), dict):
            raw[key] = {**raw.get(key, {}), **value}
        else:
            raw[key] = value
    source = f"{path} with overrides {given}" if given else str(path)
    return from_dict(raw, source=source)


__all__ = ["Config", "ConfigError", "SpriteWorldConfig", "HousesConfig", "load", "from_dict",
           "parse_overrides", "available", "config_dir"]
