"""Houses' tables in Table 5's layout: success rates per group with their intervals,
paired differences, the JSON headline, CSV, and the success-by-step curves."""

from __future__ import annotations

import csv
import io

import numpy as np

from jmandril import evaluate
from jmandril.report.results import GROUPS, HOUSES_SPLITS

HOUSES_IRL = ("mandril", "pretrain", "scratch")  # the methods with a success-by-step curve


HOUSES_NAMES = {"mandril": "MandRIL (ours)", "pretrain": "pre-trained IRL",
                "scratch": "per-task IRL", "bc": "behavioural cloning", "dagger": "DAgger",
                "expert": "expert (reference)", "zero_reward": "zero reward (reference)"}


def _houses_tasks(results: dict, name: str, split: str) -> np.ndarray | None:
    """A method's (or reference's) per-environment success at its pick, [N]."""
    if name in results["methods"]:
        cells = results["methods"][name]["splits"][split]
        return np.asarray(next(iter(cells.values()))["tasks_success"], np.float64)
    refs = results.get("reference_tasks", {}).get(split, {})
    return np.asarray(refs[name], np.float64) if name in refs else None


def _houses_matrix(per_seed: list[dict], name: str, split: str, group: str):
    """[seeds, envs of the group] success of a method or reference (None if absent)."""
    rows = []
    for res in per_seed:
        tasks = _houses_tasks(res, name, split)
        if tasks is None:
            return None
        idx = (np.arange(tasks.size) if group == "TOTAL"
               else np.asarray(res["groups"][split][group], int))
        rows.append(tasks[idx])
    return np.stack(rows) if rows and rows[0].size else None


def houses_table(per_seed: list[dict], names: list[str]) -> dict:
    """Mean success in % per split and group over environments x seeds, with a 95% CI
    from the two-level bootstrap (`evaluate.interval`: resampling seeds and environments;
    with one seed its normal interval over environments, clipped to [0, 100] as a
    success rate cannot leave it) and each seed's mean.

    Args:
      per_seed: each seed's Houses results (the same environments at every seed).

    Returns:
      {name: {split: {group: {"mean", "ci_low", "ci_high": %, "per_seed": [%],
      "envs": environments}}}}.
    """
    out = {}
    for name in names:
        out[name] = {}
        for split in HOUSES_SPLITS:
            out[name][split] = {}
            for group in GROUPS:
                x = _houses_matrix(per_seed, name, split, group)
                if x is None:  # a group may be empty in a small evaluation
                    continue
                mean, low, high = evaluate.interval(100.0 * x)
                low, high = max(low, 0.0), min(high, 100.0)
                out[name][split][group] = {
                    "mean": mean, "ci_low": low, "ci_high": high,
                    "per_seed": (100.0 * x.mean(1)).tolist(), "envs": int(x.shape[1])}
    return out


def houses_paired(per_seed: list[dict], methods_: list[str], base: str = "mandril") -> dict:
    """{method: {split: {"diff_mean", "ci_low", "ci_high"}}}: `base` minus the method's
    TOTAL success (%), environment by environment, pooled like `houses_table`."""
    out = {}
    for name in methods_:
        if name == base:
            continue
        for split in HOUSES_SPLITS:
            a = _houses_matrix(per_seed, base, split, "TOTAL")
            b = _houses_matrix(per_seed, name, split, "TOTAL")
            if a is None or b is None:
                continue
            mean, low, high = evaluate.interval(100.0 * (a - b))
            out.setdefault(name, {})[split] = {"diff_mean": mean, "ci_low": low,
                                               "ci_high": high}
    return out


HOUSES_JSON_NAMES = {"mandril": "mandril", "pretrain": "pretrain", "scratch": "per_task_irl",
                     "bc": "bc", "dagger": "dagger"}


def houses_json(per_seed: list[dict], tab: dict, paired: dict, curves: dict) -> dict:
    """The machine-readable Houses headline (docs/results/houses.json): seeds, cells,
    by_step, paired and references, every number from `houses_table` / `houses_paired`
    / `houses_curves` (the page's tables are made from the same dicts)."""
    cells = [{"method": HOUSES_JSON_NAMES[m], "split": split, "kind": group,
              "mean": v["mean"], "ci_low": v["ci_low"], "ci_high": v["ci_high"],
              "per_seed": v["per_seed"]}
             for m in HOUSES_JSON_NAMES if m in tab
             for split, by_group in tab[m].items() for group, v in by_group.items()]
    by_step = [{"method": HOUSES_JSON_NAMES[m], "split": split, "steps": int(k), "mean": v}
               for m, by_split in curves.items() for split, c in by_split.items()
               for k, v in c.items()]
    pairs = [{"method": HOUSES_JSON_NAMES[m], "split": split, **v}
             for m, by_split in paired.items() for split, v in by_split.items()]
    refs = {name: {split: tab[key][split]["TOTAL"]["mean"] for split in HOUSES_SPLITS
                   if "TOTAL" in tab.get(key, {}).get(split, {})}
            for name, key in (("expert", "expert"), ("zero", "zero_reward"))}
    out = {"seeds": [int(r["seed"]) for r in per_seed], "cells": cells, "by_step": by_step,
           "paired": pairs, "references": refs}
    # Protocol v2's picks and training curves, where the seeds' results keep them.
    picks = [{"method": HOUSES_JSON_NAMES.get(m, m), "seed": int(r["seed"]), **pick}
             for r in per_seed for m, per in r["methods"].items()
             for pick in per.get("picks", [])]
    training = [{"method": HOUSES_JSON_NAMES.get(m, m), "seed": int(r["seed"]),
                 **per["training"]}
                for r in per_seed for m, per in r["methods"].items() if "training" in per]
    # A fixed order, whatever order a kept file holds its methods in.
    order = list(HOUSES_JSON_NAMES.values())

    def rank(entry):
        m = entry["method"]
        return (order.index(m) if m in order else len(order), m, entry["seed"],
                entry.get("demos", 0))

    if picks:
        out["picks"] = sorted(picks, key=rank)
    if training:
        out["training"] = sorted(training, key=rank)
    return out


def houses_markdown(tab: dict, names: dict[str, str] | None = None) -> str:
    """Table 5's layout as a Markdown table: mean [95% CI] over environments x seeds."""
    names = HOUSES_NAMES if names is None else names
    head = "| method | " + " | ".join(f"{HOUSES_SPLITS[s]} {g}" for s in HOUSES_SPLITS
                                     for g in GROUPS) + " |"
    lines = [head, "|" + "---|" * (1 + len(HOUSES_SPLITS) * len(GROUPS))]
    for method, by_split in tab.items():
        cells = []
        for s in HOUSES_SPLITS:
            for g in GROUPS:
                v = by_split.get(s, {}).get(g)
                cells.append(f"{v['mean']:.1f} [{v['ci_low']:.1f}, {v['ci_high']:.1f}]"
                             if v else "–")
        lines.append(f"| {names.get(method, method)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def houses_csv(tab: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "split", "group", "mean_success_pct", "ci_low_pct", "ci_high_pct",
                "per_seed_pct", "envs"])
    for method, by_split in tab.items():
        for s, by_group in by_split.items():
            for g, v in by_group.items():
                w.writerow([method, s, g, f"{v['mean']:.3f}", f"{v['ci_low']:.3f}",
                            f"{v['ci_high']:.3f}", " ".join(f"{x:.3f}" for x in v["per_seed"]),
                            v["envs"]])
    return buf.getvalue()


def mean_curve(per_seed: list[dict], name: str, split: str) -> np.ndarray | None:
    """A method's TOTAL success % after each adaptation step [K], the mean over seeds and
    environments of its curves at the picked step sizes; None without a curve at every
    seed. Seeds whose step caps differ (protocol v2 doubles a cap that a seed's pick
    reaches) are averaged over the steps that every seed has."""
    curves = [next(iter(r["methods"][name]["splits"][split].values())).get("curve_success")
              for r in per_seed]
    if not curves or any(c is None or len(c) < 2 for c in curves):
        return None
    k = min(len(c) for c in curves)
    return 100 * np.mean([c[:k] for c in curves], 0)


# The step counts the curves table reads, those past a curve's end left out.
CURVE_STEPS = (0, 1, 2, 3, 5, 10, 20, 50, 100, 200, 400)


def houses_curves(per_seed: list[dict], steps=CURVE_STEPS) -> dict:
    """{method: {split: {step: mean TOTAL success %}}} over seeds and environments, for
    the IRL methods (the curves at their picked step sizes, `mean_curve`)."""
    out = {}
    for name in (m for m in per_seed[0]["methods"] if m in HOUSES_IRL):
        for split in HOUSES_SPLITS:
            mean = mean_curve(per_seed, name, split)
            if mean is not None:
                out.setdefault(name, {})[split] = {int(k): float(mean[k]) for k in steps
                                                   if k < mean.size}
    return out


def houses_picked(per_seed: list[dict], key: str) -> dict:
    """{seed: {method: its pick}} of `key` ("chosen_steps" / "chosen_lr") for every
    method that picks (one demo count in Houses)."""
    return {str(r["seed"]): {m: next(iter(per[key].values()))
                             for m, per in r["methods"].items() if per["rates_tried"]}
            for r in per_seed}


def houses_versus(head: dict, earlier: dict, labels: tuple[str, str] = ("v1", "v2")) -> str:
    """A markdown table of an earlier protocol's TOTAL success beside these results': a
    row per method both hold, a column pair per split, each "mean [low, high]". `head`
    and `earlier` are Houses headline JSONs (`houses_json`); ValueError where `earlier`
    is not one."""
    def totals(h: dict, what: str) -> dict:
        cells = h.get("cells") if isinstance(h, dict) else None
        if not isinstance(cells, list) or not all(
                isinstance(c, dict) and {"method", "split", "kind", "mean", "ci_low",
                                         "ci_high"} <= set(c) for c in cells):
            raise ValueError(f"{what} is not a Houses headline JSON (cells of method, split, "
                             "kind, mean, ci_low, ci_high).")
        return {(c["method"], c["split"]): c for c in cells if c["kind"] == "TOTAL"}

    old, new = totals(earlier, "the earlier results"), totals(head, "these results")
    names = {v: k for k, v in HOUSES_JSON_NAMES.items()}
    rows = ["| method | " + " | ".join(f"{HOUSES_SPLITS[s]} TOTAL, {v}" for s in HOUSES_SPLITS
                                       for v in labels) + " |",
            "|---" * (1 + 2 * len(HOUSES_SPLITS)) + "|"]
    for m in dict.fromkeys(m for m, _ in new):
        if not all((m, s) in old and (m, s) in new for s in HOUSES_SPLITS):
            continue
        rows.append(f"| {HOUSES_NAMES.get(names.get(m, m), m)} | " + " | ".join(
            f"{c['mean']:.1f} [{c['ci_low']:.1f}, {c['ci_high']:.1f}]"
            for s in HOUSES_SPLITS for c in (old[m, s], new[m, s])) + " |")
    return "\n".join(rows) if len(rows) > 2 else f"(no method is in both {' and '.join(labels)})"


def houses_diff(v: dict) -> str:
    return f"{v['diff_mean']:+.1f} [{v['ci_low']:+.1f}, {v['ci_high']:+.1f}]"

