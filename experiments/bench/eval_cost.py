"""What one method's meta-test evaluation costs, this code against another commit.

    .venv/bin/python experiments/bench/eval_cost.py --against REV [--method mandril]
        [--run DIR] [--tasks 4] [--rounds 2] [--config cpu_v2] [--data DIR]

One evaluation is `evaluate.evaluate_entries` for one method at seed 0 under the config's
rule (cpu_v2, houses_cpu_v2: the half-decade grid, its rate and step extensions), the
family's default demo counts, validation and both test splits cut to their first
`--tasks` tasks or environments (the cost is linear in them), no cache; the config's
`env` names the family (data: its default directory). MandRIL and pre-training adapt a
training run's best
checkpoint (`--run`, its method and its config's adaptation) or else the Glorot init of
seed 0; scratch is its own. A trained prior's picks sit at the step cap far more often
than an untrained one's, so they run the step extensions. Each round times this
code and the commit REV (a temporary git worktree, imported first) in separate processes,
alternating; each process compiles afresh (the persistent compilation cache is off), so
compiling counts alike in both. The two must give the same numbers: a lever measured
here is bitwise-neutral, or the command fails.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _child(args) -> None:
    import dataclasses

    import jax

    from jmandril import config, evaluate
    from jmandril import family as family_lib

    cfg = config.load(args.config)
    if args.run:
        _, (entry,) = evaluate.load_entries([args.run], baselines=False)
        args.method, cfg, params = entry.method, entry.cfg, entry.params
    fam = family_lib.get(cfg.env)
    load = fam.scoring.load

    def first(data_dir, split, c, limit=0):  # validation too, whatever its own size
        data = load(data_dir, split, c, args.tasks)
        return jax.tree_util.tree_map(lambda x: x[:args.tasks], data)

    fam = dataclasses.replace(fam, scoring=dataclasses.replace(fam.scoring, load=first))
    if not args.run:
        params = fam.init_params(args.method, cfg, jax.random.key(0)) if (
            args.method in fam.methods) else None
    entry = evaluate.Entry(args.method, args.method, cfg, params,
                           None if params is None else f"bench:{args.method}")
    data_dir = args.data or fam.default_data
    # The family's default demo counts, else the most there are (`evaluate_runs`).
    demos = list(fam.scoring.default_demos) or [fam.scoring.max_demos(
        first(data_dir, fam.scoring.val_split, cfg))]
    t0 = time.perf_counter()
    out = evaluate.evaluate_entries(fam, [entry], data_dir=data_dir, demos=demos, seed=0,
                                    progress=False)
    seconds = time.perf_counter() - t0
    per = out["methods"][args.method]
    numbers = {split: {n: {k: v for k, v in cell.items() if k.startswith("tasks_")}
                       for n, cell in cells.items()} for split, cells in per["splits"].items()}
    digest = hashlib.sha256(json.dumps([numbers, per["meta_val"], per.get("picks")],
                                       sort_keys=True).encode()).hexdigest()[:16]
    print(json.dumps({"seconds": seconds, "digest": digest,
                      "steps": per["chosen_steps"], "caps": sorted(
                          {p["steps_cap"] for p in per.get("picks", [])})}))


def _run(src: Path, args) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src), JAX_ENABLE_COMPILATION_CACHE="false")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd = [sys.executable, __file__, "--child", "--method", args.method, "--tasks",
           str(args.tasks), "--config", args.config]
    cmd += (["--run", args.run] if args.run else []) + (["--data", args.data] if args.data
                                                         else [])
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    if done.returncode:
        sys.exit(f"eval_cost: error: the evaluation under {src} failed:\n"
                 + done.stderr.strip().splitlines()[-1])
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", help="the commit to compare with (required)")
    p.add_argument("--method", default="mandril",
                   choices=("mandril", "pretrain", "scratch", "bc", "dagger"))
    p.add_argument("--run", help="a SpriteWorld training run whose best checkpoint adapts")
    p.add_argument("--tasks", type=int, default=4)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--config", default="cpu_v2")
    p.add_argument("--data", help="the data set (default: the family's own directory)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return _child(args)
    if not args.against:
        p.error("--against REV is required (the commit to compare this code with).")
    if args.tasks < 1 or args.rounds < 1:
        p.error(f"--tasks and --rounds must be >= 1, got {args.tasks} and {args.rounds}.")
    if args.run and not (Path(args.run) / "run.json").is_file():
        sys.exit(f"eval_cost: error: --run {args.run} is not a training run (no run.json).")
    from jmandril import config, family

    try:
        fam = family.get(config.load(args.config).env)
    except ValueError as e:
        sys.exit(f"eval_cost: error: {e}")
    data = args.data or fam.default_data
    if not (Path(data) / "manifest.json").is_file():
        sys.exit(f"eval_cost: error: no {fam.name} data set in {data} (make one with "
                 f"`jmandril data {fam.name} --out {data}`).")
    rev = subprocess.run(["git", "rev-parse", "--verify", f"{args.against}^{{commit}}"],
                         cwd=ROOT, capture_output=True, text=True)
    if rev.returncode:
        sys.exit(f"eval_cost: error: {args.against!r} is not a commit of this repository.")
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "old"
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), rev.stdout.strip()],
                       cwd=ROOT, check=True, capture_output=True)
        try:
            sources = {"old": tree / "src", "new": ROOT / "src"}
            times = {name: [] for name in sources}
            seen = {}
            for r in range(args.rounds):
                for name, src in sources.items():
                    res = _run(src, args)
                    times[name].append(res["seconds"])
                    seen.setdefault(name, res)
                    print(f"round {r + 1} {name}: {res['seconds']:.1f} s  (digest "
                          f"{res['digest']}, step caps {res['caps']})", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT,
                           capture_output=True)
    if seen["old"]["digest"] != seen["new"]["digest"]:
        sys.exit("eval_cost: error: the two commits give different numbers "
                 f"({seen['old']['digest']} against {seen['new']['digest']}).")
    ratios = [n / o for o, n in zip(times["old"], times["new"], strict=True)]
    what = args.run or args.method
    print(f"{what}, {args.tasks} tasks per split, {args.config}: old "
          f"{min(times['old']):.1f}-{max(times['old']):.1f} s, new "
          f"{min(times['new']):.1f}-{max(times['new']):.1f} s, new/old "
          f"{min(ratios):.2f}-{max(ratios):.2f} (same numbers)")


if __name__ == "__main__":
    main()
