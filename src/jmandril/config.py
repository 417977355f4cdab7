"""Training configs: JSON files in experiments/configs/, validated before anything runs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

METHODS = ("mandril", "pretrain", "democond", "lstm")
# Keys that only meta-test evaluation reads: a finished run is reused when they change.
EVAL_ONLY = ("adapt_lrs", "scratch_lrs")
D_TR = ("demos", "expert", "expert_starts")
INPUT_NORMS = ("unit", "terrain")  # `nets.image_to_input`
CONFIG_DIR = Path(__file__).resolve().parents[2] / "experiments" / "configs"


@dataclasses.dataclass(frozen=True)
class Config:
    """Hyper-parameters of a SpriteWorld training run (Table 2 names in brackets).

    d_tr: MandRIL's inner loss: "demos" (sampled demos of the training environment),
      "expert" (its cached exact expert visitations, from the whole start
      distribution) or "expert_starts" (the expert's exact visitations from the
      start states of `train_demos` sampled demos: those demos in expectation, so
      the inner step sees what a few demos cover, without their sampling noise).
      The conditional models always take `train_demos` sampled demos as their input.
    d_test: "same_env" (20 other demos of the training environment, disjoint from
      D_tr) or "other_env" (the cached expert visitations of the task's second
      environment: the same units at new positions, as meta-test is scored).
    task_map: how tasks are batched, in a meta-batch and at meta-test adaptation
      (`parallel.map_tasks`; see `maml.batch_meta_loss`).
    augment: training-time augmentation of each drawn task by the grid's symmetries
      (`envs.spriteworld.symmetry`): "none", "flip" (a mirror, half the time) or
      "dihedral" (one of the 8 rotations and mirrors); both environments of a task
      get the same one. Evaluation never augments.
    equivariant: the reward CNN averaged over those 8 symmetries (`nets.RewardCNN`),
      so that its reward map moves with the image exactly (the demo-conditional net's
      too, its demo channel moving with them; the LSTM's map is not transformed, so
      only its CNN is averaged); 8x the CNN's cost.
    layer_scales: MandRIL's CNN gets a learned scalar scale per layer (`nets.Conv`),
      which its inner SGD does not adapt and which is then a per-layer step size of
      it, so that meta-training learns how far one inner step moves each layer
      (Meta-SGD / MAML++ style, one rate per layer); the outer Adam moves the
      log-scales at `layer_scale_lr` (0: outer_lr). The baselines learn no
      adaptation rule, so their nets are unchanged.
    input_norm: how every method's net sees the image (`nets.image_to_input`):
      "unit" (pixels in [0, 1]) or "terrain" (each channel standardised by the
      terrain tiles' mean and spread, so the terrain is near 0).
    """

    description: str = ""
    env: str = "spriteworld"  # or "houses" (methods_houses)
    widths: tuple[int, int, int, int] = (256, 128, 64, 64)
    batch_size: int = 16
    meta_steps: int = 1000
    outer_lr: float = 1e-4  # alpha
    outer_schedule: str = "constant"  # or "cosine": alpha decays to 0 over meta_steps
    # Validate (and save as best) the parameters' moving average with this decay
    # (Polyak averaging, `train.track_param_ema`); 0: the raw parameters.
    param_ema: float = 0.0
    inner_lr: float = 1e-3  # beta
    inner_steps: int = 1
    l2: float = 0.0
    clip_norm: float = 0.0  # clip the outer gradient's global norm (0: no clipping)
    first_order: bool = False
    train_demos: int = 1
    d_tr: str = "demos"
    d_test: str = "other_env"
    adapt_steps: int = 20
    scratch_lr: float = 1e-3
    scratch_steps: int = 20
    # Meta-test adaptation step sizes tried on meta-val, each method and demo count
    # picking its own (with its step count); empty: inner_lr (SGD) / scratch_lr (Adam).
    adapt_lrs: tuple[float, ...] = ()
    scratch_lrs: tuple[float, ...] = ()
    eval_every: int = 100
    val_tasks: int = 32
    checkpoint_every: int = 100
    task_map: str = "unroll"
    augment: str = "none"
    equivariant: bool = False
    layer_scales: bool = False
    layer_scale_lr: float = 0.0
    input_norm: str = "unit"
    # Tasks per compiled call, in training (slots per device) and at meta-test
    # adaptation; 0: the whole batch (or split) at once.
    task_chunk: int = 0
    lstm_hidden: int = 128
    lstm_embedding: int = 64
    # Houses baselines (methods_houses): per-task IRL's momentum; BC / DAgger.
    momentum: float = 0.9
    bc_lr: float = 1e-3
    bc_steps: int = 100
    dagger_steps: int = 20
    seed: int = 0

    def __post_init__(self):
        problems = []
        if len(self.widths) != 4 or any(int(w) < 1 for w in self.widths):
            problems.append(f"widths must be 4 positive ints, got {self.widths}")
        for name in ("batch_size", "meta_steps", "inner_steps", "train_demos", "eval_every",
                     "val_tasks", "checkpoint_every", "adapt_steps", "scratch_steps",
                     "lstm_hidden", "lstm_embedding", "bc_steps", "dagger_steps"):
            if int(getattr(self, name)) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("outer_lr", "inner_lr", "scratch_lr", "bc_lr"):
            if not float(getattr(self, name)) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("adapt_lrs", "scratch_lrs"):
            if bad_step_sizes(getattr(self, name)):
                problems.append(f"{name} must be distinct step sizes > 0, "
                                f"got {list(getattr(self, name))}")
        if float(self.clip_norm) < 0:
            problems.append(f"clip_norm must be >= 0, got {self.clip_norm}")
        if float(self.l2) < 0:
            problems.append(f"l2 must be >= 0, got {self.l2}")
        if self.env not in ("spriteworld", "houses"):
            problems.append(f"env must be 'spriteworld' or 'houses', got {self.env!r}")
        if not 0 <= float(self.param_ema) < 1:
            problems.append(f"param_ema must be in [0, 1), got {self.param_ema}")
        if not 0 <= float(self.momentum) < 1:
            problems.append(f"momentum must be in [0, 1), got {self.momentum}")
        if self.outer_schedule not in ("constant", "cosine"):
            problems.append(f"outer_schedule must be 'constant' or 'cosine', "
                            f"got {self.outer_schedule!r}")
        if self.d_tr not in D_TR:
            problems.append(f"d_tr must be one of {', '.join(map(repr, D_TR))}, got "
                            f"{self.d_tr!r}")
        if self.d_test not in ("same_env", "other_env"):
            problems.append(f"d_test must be 'same_env' or 'other_env', got {self.d_test!r}")
        if int(self.task_chunk) < 0 or (self.task_chunk and self.batch_size % self.task_chunk):
            problems.append(f"task_chunk ({self.task_chunk}) must divide batch_size "
                            f"({self.batch_size}), or be 0")
        if self.task_map not in ("unroll", "vmap", "map"):
            problems.append(f"task_map must be 'unroll', 'vmap' or 'map', got {self.task_map!r}")
        if self.augment not in ("none", "flip", "dihedral"):
            problems.append(f"augment must be 'none', 'flip' or 'dihedral', got {self.augment!r}")
        elif self.augment != "none" and self.env != "spriteworld":
            problems.append(f"augment {self.augment!r} is for SpriteWorld's square grid; "
                            f"use 'none' with env {self.env!r}")
        if not isinstance(self.layer_scales, bool):
            problems.append(f"layer_scales must be true or false, got {self.layer_scales!r}")
        elif self.layer_scales and self.env != "spriteworld":
            problems.append("layer_scales is for SpriteWorld's MandRIL CNN; use false with "
                            f"env {self.env!r}")
        if not float(self.layer_scale_lr) >= 0:
            problems.append(f"layer_scale_lr must be >= 0, got {self.layer_scale_lr!r}")
        elif self.layer_scale_lr and not self.layer_scales:
            problems.append("layer_scale_lr is the step size of the layer scales; set "
                            "layer_scales to true, or layer_scale_lr to 0")
        if self.input_norm not in INPUT_NORMS:
            problems.append(f"input_norm must be one of {', '.join(map(repr, INPUT_NORMS))}, "
                            f"got {self.input_norm!r}")
        elif self.input_norm != "unit" and self.env != "spriteworld":
            problems.append(f"input_norm {self.input_norm!r} is for SpriteWorld's images; "
                            f"use 'unit' with env {self.env!r}")
        if not isinstance(self.equivariant, bool):
            problems.append(f"equivariant must be true or false, got {self.equivariant!r}")
        elif self.equivariant and self.env != "spriteworld":
            problems.append(f"equivariant is for SpriteWorld's square grid; use false with "
                            f"env {self.env!r}")
        if problems:
            raise ValueError("bad config: " + "; ".join(problems) + ".")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def bad_step_sizes(rates) -> bool:
    """Whether a step-size grid holds a non-number, a size <= 0 (or NaN) or a repeat."""
    return (not all(isinstance(r, (int, float)) and not isinstance(r, bool) and r > 0
                    for r in rates) or len(set(rates)) != len(rates))


def from_dict(raw: dict, *, source: str = "config") -> Config:
    """Builds a Config, rejecting unknown keys by name."""
    known = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"{source}: unknown keys {unknown}; valid keys are {sorted(known)}.")
    raw = dict(raw)
    if "widths" in raw:
        raw["widths"] = tuple(int(w) for w in raw["widths"])
    for name in ("adapt_lrs", "scratch_lrs"):
        if name in raw:
            if not isinstance(raw[name], (list, tuple)):
                raise ValueError(f"{source}: {name} must be a list of step sizes, "
                                 f"got {raw[name]!r}.")
            raw[name] = tuple(raw[name])
    return Config(**raw)


def parse_overrides(items: list[str] | None) -> dict:
    """Parses ["KEY=VALUE", ...] (VALUE as JSON, else a string) into overrides."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}.")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def available() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def load(name_or_path: str, **overrides) -> Config:
    """Loads experiments/configs/NAME.json (or a path to a JSON file)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.json"
    if not path.is_file():
        raise ValueError(
            f"unknown config {name_or_path!r}; choose one of {available()} or give a JSON path."
        )
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}.") from err
    raw.update({k: v for k, v in overrides.items() if v is not None})
    return from_dict(raw, source=str(path))
