"""Reproduces the Houses (SUNCG stand-in) experiment, Table 5's layout, in one command.

  .venv/bin/python experiments/houses/reproduce.py   # houses_cpu config, cpu data preset
  .venv/bin/python experiments/houses/reproduce.py --config houses_paper --preset paper \
      --data data/houses --out runs/houses-paper --eval-envs 0        # on a GPU

For each seed it trains MandRIL and pre-trained IRL with `jmandril train` (run
directories under OUT/seedN/, resumed if interrupted), then adapts every method on
each held-out environment's 5 demos (TEST: new tasks and starts in the training
houses; UNSEEN HOUSES) and writes OUT/results.{json,csv,md} and OUT/houses_success.png.
The IRL methods' step counts (at most `adapt_steps` for MandRIL and pre-trained IRL,
`scratch_steps` for per-task IRL) are chosen per seed on the validation environments,
as SpriteWorld's evaluation chooses them on meta-val; results.json also holds the
table after the config's full step counts. Each seed's evaluation and validation are
saved (OUT/seedN/eval.npz, val.npz) as they finish, so a rerun picks up where it
stopped. The paper config (`--config houses_paper --preset paper`) runs the same
command on a GPU.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from jmandril import config as config_lib
from jmandril import evaluate_houses as E
from jmandril import train as train_lib
from jmandril.envs.houses import dataset
from jmandril.envs.houses import methods as M
from jmandril.io import atomic_path, write_json, write_npz, write_text

NAMES = {"mandril": "MandRIL (ours)", "pretrain": "pre-trained IRL", "scratch": "per-task IRL",
         "bc": "behavioural cloning", "dagger": "DAgger", "expert": "expert (reference)",
         "zero_reward": "zero reward (reference)"}
PAPER = {  # Table 5 (appendix D): success %, TEST / UNSEEN HOUSES x PICK / NAV / TOTAL
    "dagger": (1.0, 12.8, 7.5, 7.4, 15.5, 11.8),
    "mandril": (52.3, 90.7, 77.3, 56.3, 91.0, 82.6),
}


def _cached(path: Path, compute):
    """{split: {name: array}} from `path`, or computed and saved there atomically."""
    if path.is_file():
        with np.load(path) as z:
            flat = {k: z[k] for k in z.files}
        splits = sorted({k.split("/", 1)[0] for k in flat})
        return {s: {k.split("/", 1)[1]: v for k, v in flat.items() if k.startswith(s + "/")}
                for s in splits}
    out = compute()
    with atomic_path(path) as tmp:
        write_npz(tmp, {f"{s}/{k}": v for s, r in out.items() for k, v in r.items()})
    return out


def _eval_seed(run_dirs, data, data_dir, seed, root: Path):
    """One seed's evaluation and validation curves, each cached under `root` (a rerun
    reads them back); returns (results at the validation-chosen steps, chosen steps,
    results at the config's step counts, validation curves)."""
    runs = [str(d) for d in run_dirs.values()]
    raw = _cached(root / "eval.npz", lambda: E.evaluate_runs(runs, data, seed=seed)[1])
    for s in E.SPLITS:
        if raw[s]["kind"].shape[0] != data[s].num_envs:
            raise SystemExit(f"{root / 'eval.npz'} holds {raw[s]['kind'].shape[0]} {s} "
                             f"environments, not the {data[s].num_envs} of --eval-envs; "
                             "use another --out or delete it.")
    val = _cached(root / "val.npz",
                  lambda: {"val": E.validation_curves(runs, data_dir, seed=seed)})["val"]
    steps = E.choose_steps(val)
    return E.at_steps(raw, steps), steps, raw, val


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="houses_cpu")
    p.add_argument("--preset", default="cpu", help="data preset generated if --data is missing")
    p.add_argument("--data", default="data/houses-cpu")
    p.add_argument("--out", default="runs/houses-cpu")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--eval-envs", type=int, default=32,
                   help="evaluate the first N environments of each split (0: all); 32 keeps "
                        "3 seeds of the cpu config under 90 minutes on 2 cores")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    cfg = config_lib.load(args.config, **config_lib.parse_overrides(args.set))
    if cfg.env != "houses":
        raise SystemExit(f"config {args.config!r} is not a Houses config (env {cfg.env!r}).")
    if not (Path(args.data) / "manifest.json").is_file():
        print(f"generating the {args.preset} Houses data set into {args.data}")
        dataset.generate(args.data, seed=0, preset=args.preset)
    out = Path(args.out)
    splits = tuple(E.SPLITS)
    data = E.load_splits(args.data, args.eval_envs)
    seeds = [int(s) for s in args.seeds.split(",")]
    per_seed, per_seed_fixed, chosen, val_curves = [], [], {}, {}
    for seed in seeds:
        seed_cfg = config_lib.from_dict({**cfg.to_json(), "seed": seed})
        run_dirs = {}
        for method in M.TRAIN_METHODS:
            run = out / f"seed{seed}" / method
            run_dirs[method] = run
            if not (run / "summary.json").is_file():  # else train() checks and reuses it
                print(f"training {method}, seed {seed} -> {run}", flush=True)
            train_lib.train(method, seed_cfg, data_dir=args.data, out=str(run),
                            resume=(run / "run.json").is_file(), config_name=args.config)
        res, steps, raw, val = _eval_seed(run_dirs, data, args.data, seed, out / f"seed{seed}")
        per_seed.append(res)
        per_seed_fixed.append(raw)
        chosen[str(seed)] = steps
        val_curves[str(seed)] = {m: np.round(100 * val[f"{m}_curve"].mean(0), 2).tolist()
                                 for m in steps}
        print(f"seed {seed}: adaptation steps chosen on validation {steps}", flush=True)
    shown = [m for m in M.METHODS] + list(E.REFERENCES)
    tab = E.table(per_seed, shown)
    tab_fixed = E.table(per_seed_fixed, list(E.IRL_METHODS))
    md = E.markdown(tab, NAMES)
    E.plot({m: tab[m] for m in M.METHODS}, out / "houses_success.png", NAMES)
    E.plot_curves(per_seed, out / "houses_adaptation.png", NAMES)
    curves = E.curve_table(per_seed)
    seconds = time.perf_counter() - t0
    write_json(out / "results.json", {
        "config": cfg.to_json(), "config_name": args.config, "data": str(Path(args.data)),
        "data_manifest": dataset.read_manifest(args.data), "seeds": seeds,
        "eval_envs": {s: int(data[s].num_envs) for s in splits}, "table": tab,
        "chosen_steps": chosen, "validation_success_by_step": val_curves,
        "table_at_config_steps": tab_fixed,
        "success_by_adaptation_step": curves,
        "paper": {m: dict(zip([f"{s}/{g}" for s in splits for g in E.GROUPS], v, strict=True))
                  for m, v in PAPER.items()},
        "seconds": seconds, "command": " ".join(sys.argv)})
    write_text(out / "results.csv", E.csv_text(tab))
    write_text(out / "results.md", md)
    print(md)
    print(f"IRL methods after the config's step counts (adapt_steps {cfg.adapt_steps}, "
          f"scratch_steps {cfg.scratch_steps}), not chosen on validation:")
    print(E.markdown(tab_fixed, NAMES))
    print("TOTAL success (%) after 0/1/2/3/5/10/20 adaptation steps:")
    for m, by_split in curves.items():
        print(f"  {NAMES[m]:>16}: " + "; ".join(
            f"{E.SPLITS[s]} " + " ".join(f"{v:.0f}" for v in c.values())
            for s, c in by_split.items()))
    print("paper (Table 5): MandRIL", PAPER["mandril"], "DAgger", PAPER["dagger"])
    print(f"houses reproduce took {seconds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
