"""Reading results files: results.json (`evaluate.evaluate_runs`) and Houses' per-seed
results, validated against their layout with one-line errors; the names of splits and
metrics that the tables read."""

from __future__ import annotations

import json
from pathlib import Path

from jmandril.config import ENVS
from jmandril.envs.houses.methods import ENV as HOUSES
from jmandril.envs.spriteworld import methods

TEST_SPLITS = methods.TEST_SPLITS


def read_results(path: str | Path, env: str | None = None) -> dict:
    """Reads a results.json written by `evaluate.evaluate_runs` (a directory holding one,
    or its path), with clear errors; `env` requires that environment's."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; `jmandril evaluate ... --out DIR` "
                                "writes DIR/results.json.")
    try:
        results = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({err}); re-run `jmandril evaluate`.") \
            from None
    missing = [k for k in ("methods", "references", "demos") if k not in results] \
        if isinstance(results, dict) else ["methods", "references", "demos"]
    found = results.get("env", methods.ENV) if not missing else None
    if found is not None and found not in ENVS:
        raise ValueError(f"{path}: 'env' must be one of {', '.join(map(repr, ENVS))}, got "
                         f"{found!r}.")
    if not missing and not isinstance(results["references"], dict):
        raise ValueError(f"{path}: 'references' must be an object, got "
                         f"{type(results['references']).__name__}.")
    splits = HOUSES_SPLITS if found == HOUSES else TEST_SPLITS
    if not missing:
        missing = [f"references for {s}" for s in splits if s not in results["references"]]
    if missing:
        raise ValueError(f"{path} is not a jmandril results file (no {', '.join(missing)}).")
    if env is not None and found != env:
        raise ValueError(f"{path} holds {found} results; this needs {env} results.")
    bad = _results_type_errors(results, splits)
    if bad:
        raise ValueError(f"{path} is not a jmandril results file: {bad}.")
    # Files are written with sorted keys; tables list the methods in a fixed order.
    rank = {name: i for i, name in enumerate(ORDER)}
    results["methods"] = dict(sorted(results["methods"].items(),
                                     key=lambda kv: rank.get(kv[0].split(":")[0], len(rank))))
    return results


def _is_num(v) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))


def _nums(v) -> bool:
    """A number, or a (nested) list of numbers; None stands for a missing figure."""
    return _is_num(v) or (isinstance(v, list) and all(_nums(x) for x in v))


def _pair(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_is_num(x) for x in v)


def _cell_errors(cell, where: str, metrics: tuple[str, ...]) -> str | None:
    if not isinstance(cell, dict):
        return f"{where} must be an object"
    missing = [m for m in metrics if m not in cell]
    if missing:
        return f"{where}.{missing[0]} is missing"
    for k, v in cell.items():
        if k.startswith(("tasks_", "curve_", "per_seed_", "ci_", "tail_", "diverged")):
            ok, want = _nums(v), "numbers"
        else:
            ok, want = _pair(v), "[mean, ci]"
        if not ok:
            return f"{where}.{k} must be {want}, got {v!r}"[:300]
    return None


def _picks_errors(per: dict, name: str, demos: list, pooled: bool) -> str | None:
    """The picks' fields: chosen_*, demo count -> a number (pooled over seeds: a list
    of them, one per seed), and meta_val, demo count -> an object (pooled: a list)."""
    one = (lambda v: isinstance(v, list) and all(map(_is_num, v))) if pooled else _is_num
    for key in ("chosen_lr", "chosen_lr_soft", "chosen_steps", "chosen_steps_soft"):
        if key not in per:
            continue
        picks = per[key]
        if not isinstance(picks, dict) or any(str(n) not in picks for n in demos):
            return f"methods.{name}.{key} must map every demo count to a pick"
        if not all(one(v) for v in picks.values()):
            return (f"methods.{name}.{key} must hold " + ("a list of numbers per demo count"
                                                          if pooled else "numbers"))
    for suffix in ("", "_soft"):
        if ("chosen_lr" + suffix in per) != ("chosen_steps" + suffix in per):
            return f"methods.{name} must hold chosen_lr{suffix} and chosen_steps{suffix} together"
    for key, tp in (("config", dict), ("method", str), ("rates_tried", list),
                    ("meta_val", list if pooled else dict)):
        if key in per and not isinstance(per[key], tp):
            return f"methods.{name}.{key} has the wrong type ({type(per[key]).__name__})"
    vals = per.get("meta_val", [] if pooled else {})
    for by_count in (vals if pooled else [vals]):
        if not isinstance(by_count, dict) or not all(
                isinstance(v, dict) and all(isinstance(r, dict) for r in v.values())
                for v in by_count.values()):
            return f"methods.{name}.meta_val must map demo counts to step sizes to objects"
    return None


# What every SpriteWorld reference row needs, per split.
_REFERENCES = tuple(f"{ref}_{env}{kind}" for ref in ("zero", "goal_unknown_oracle", "true")
                    for env in ("train", "test") for kind in ("", "_soft"))


def _results_type_errors(results: dict, splits) -> str | None:
    """The first field of a results file that is missing or of the wrong type, in words
    (a schema of what the tables read)."""
    houses = results.get("env") == HOUSES
    demos = results["demos"]
    if not isinstance(demos, list) or not demos or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in demos):
        return f"'demos' must be a non-empty list of counts >= 1, got {demos!r}"
    if not isinstance(results["methods"], dict):
        return f"'methods' must be an object, got {type(results['methods']).__name__}"
    metrics = ("success",) if houses else methods.METRICS
    for name, per in results["methods"].items():
        if not isinstance(per, dict) or not isinstance(per.get("splits"), dict):
            return f"methods.{name} must be an object with a 'splits' object"
        for split in splits:
            cells = per["splits"].get(split)
            if not isinstance(cells, dict):
                return f"methods.{name}.splits.{split} must map demo counts to objects"
            for n in ([] if houses else demos):
                if str(n) not in cells:
                    return f"methods.{name}.splits.{split}.{n} is missing"
            for n, cell in cells.items():
                bad = _cell_errors(cell, f"methods.{name}.splits.{split}.{n}", metrics)
                if bad:
                    return bad
        bad = _picks_errors(per, name, [] if houses else demos, "seeds" in results)
        if bad:
            return bad
    for split in splits:
        refs = results["references"].get(split)
        if not isinstance(refs, dict):
            return f"references.{split} must be an object"
        for k in ([] if houses else _REFERENCES):
            if k not in refs:
                return f"references.{split}.{k} is missing"
        for k, v in refs.items():
            if not (_pair(v) or (houses and _nums(v))):
                return f"references.{split}.{k} must be [mean, ci], got {v!r}"[:300]
    return None


def load_results(path: str | Path) -> dict:
    """Reads a SpriteWorld results.json (see `read_results`)."""
    return read_results(path, methods.ENV)


def _metric_parts(metric: str) -> tuple[str, str]:
    """"evd_test_soft" -> ("test", "soft"), with a clear error for anything else."""
    if metric not in methods.METRICS:
        raise ValueError(f"unknown metric {metric!r}; choose one of "
                         f"{', '.join(methods.METRICS)}.")
    _, env, kind = metric.split("_")
    return env, kind


def _ref_key(ref: str, env: str, kind: str) -> str:
    return f"{ref}_{env}" + ("_soft" if kind == "soft" else "")


# The order tables list methods in (others follow, in their stored order).
ORDER = ("mandril", "mandril_expert", "mandril_demos", "pretrain", "democond", "lstm",
         "democond_paper", "lstm_paper", "scratch")


HOUSES_SPLITS = {"test": "TEST", "unseen": "UNSEEN HOUSES"}


GROUPS = ("PICK", "NAV", "TOTAL")

