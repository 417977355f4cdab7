"""Trains a few steps of each environment's main method and scores it, through the CLI
only, so that two versions of jmandril can be compared: a refactor should change no
figure.

  python experiments/bench/refactor_check.py --out after.json
  python experiments/bench/refactor_check.py --out after.json --compare before.json

`--jmandril "python -m jmandril.cli"` with PYTHONPATH pointing at another checkout's
src/ runs that version; `--flat` passes config overrides without their section (the
configs before sections existed). Prints the largest absolute difference of every
figure (training losses, gradient norms, validation scores, per-task meta-test EVDs,
Houses success rates).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPRITEWORLD_SET = {
    "batch_size": 4, "eval_every": 3, "checkpoint_every": 3, "val_tasks": 4,
    "task_chunk": 2, "adapt_steps": 2, "scratch_steps": 2, "adapt_lrs": [0.001, 0.01],
    "scratch_lrs": [0.01], "spriteworld.widths": [8, 8, 4, 4],
}
HOUSES_SET = {
    "batch_size": 2, "eval_every": 2, "checkpoint_every": 2, "val_tasks": 2, "task_chunk": 2,
    "adapt_steps": 2, "scratch_steps": 2, "houses.bc_steps": 2, "houses.dagger_steps": 1,
}


def _sets(table: dict, flat: bool) -> list[str]:
    out = []
    for key, value in table.items():
        key = key.split(".")[-1] if flat else key
        out += ["--set", f"{key}={json.dumps(value)}"]
    return out


def _run(cmd: list[str]) -> None:
    print("$", " ".join(shlex.quote(c) for c in cmd), flush=True)
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")


def _metrics(run: Path) -> dict:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return {f"step{r['step']}.{k}": v for r in rows for k, v in r.items() if k != "step"}


def _flatten(prefix: str, x, out: dict) -> None:
    if isinstance(x, dict):
        for k, v in x.items():
            _flatten(f"{prefix}.{k}", v, out)
    elif isinstance(x, list) and all(isinstance(v, (int, float)) for v in x):
        for i, v in enumerate(x):
            out[f"{prefix}[{i}]"] = v
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        out[prefix] = x


def collect(jm: list[str], root: Path, flat: bool) -> dict:
    figures: dict[str, float] = {}
    sw, sw_run, sw_eval = root / "sw", root / "sw-run", root / "sw-eval"
    _run(jm + ["data", "spriteworld", "--out", str(sw), "--seed", "11", "--train-tasks", "12",
               "--val-tasks", "4", "--test-tasks", "4", "--demos", "4"])
    _run(jm + ["train", "--method", "mandril", "--config", "cpu", "--data", str(sw), "--out",
               str(sw_run), "--meta-steps", "3"] + _sets(SPRITEWORLD_SET, flat))
    figures.update({f"spriteworld.train.{k}": v for k, v in _metrics(sw_run).items()})
    _run(jm + ["evaluate", str(sw_run), "--data", str(sw), "--demos", "1,2", "--out",
               str(sw_eval)])
    res = json.loads((sw_eval / "results.json").read_text())
    for name, per in res["methods"].items():
        for split, cells in per["splits"].items():
            for n, cell in cells.items():
                for k, v in cell.items():
                    if k.startswith("tasks_"):
                        _flatten(f"spriteworld.eval.{name}.{split}.{n}.{k}", v, figures)
    hs, hs_run, hs_eval = root / "hs", root / "hs-run", root / "hs-eval"
    _run(jm + ["data", "houses", "--out", str(hs), "--seed", "0", "--preset", "tiny"])
    _run(jm + ["train", "--method", "mandril", "--config", "houses_cpu", "--data", str(hs),
               "--out", str(hs_run), "--meta-steps", "2"] + _sets(HOUSES_SET, flat))
    figures.update({f"houses.train.{k}": v for k, v in _metrics(hs_run).items()})
    _run(jm + ["evaluate", str(hs_run), "--data", str(hs), "--out", str(hs_eval),
               "--eval-envs", "2"])
    res = json.loads((hs_eval / "results.json").read_text())
    if "table" in res:  # the layout before the evaluation protocol
        for method, by_split in res["table"].items():
            for split, by_group in by_split.items():
                for group, v in by_group.items():
                    figures[f"houses.eval.{method}.{split}.{group}"] = v["mean"]
        return figures
    for split, groups in res["groups"].items():
        tasks = {m: next(iter(per["splits"][split].values()))["tasks_success"]
                 for m, per in res["methods"].items()}
        tasks.update(res["reference_tasks"][split])
        for method, values in tasks.items():
            for group, idx in {**groups, "TOTAL": list(range(len(values)))}.items():
                if idx:
                    figures[f"houses.eval.{method}.{split}.{group}"] = (
                        100.0 * sum(values[i] for i in idx) / len(idx))
    return figures


def compare(now: dict, then: dict) -> float:
    only = sorted(set(now) ^ set(then))
    if only:
        print(f"{len(only)} figures in one file only, e.g. {only[:5]}")
    worst, where = 0.0, None
    for k in sorted(set(now) & set(then)):
        a, b = now[k], then[k]
        if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
            continue
        d = abs(a - b)
        if not d <= worst:
            worst, where = d, k
    n = len(set(now) & set(then))
    print(f"{n} figures compared; largest absolute difference {worst:.3g}"
          + (f" ({where}: {now[where]!r} vs {then[where]!r})" if where else " (bitwise equal)"))
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="JSON file of the figures to write")
    parser.add_argument("--compare", default=None, help="an earlier --out to compare with")
    parser.add_argument("--jmandril", default=f"{sys.executable} -m jmandril.cli",
                        help="the command that runs jmandril")
    parser.add_argument("--flat", action="store_true",
                        help="config overrides without their section (older configs)")
    args = parser.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        figures = collect(shlex.split(args.jmandril), Path(tmp), args.flat)
    Path(args.out).write_text(json.dumps(figures, indent=1, sort_keys=True))
    print(f"{len(figures)} figures in {args.out} ({time.perf_counter() - t0:.0f} s)")
    if args.compare:
        compare(figures, json.loads(Path(args.compare).read_text()))


if __name__ == "__main__":
    main()
