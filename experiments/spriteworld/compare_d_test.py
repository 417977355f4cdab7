"""Which outer loss works better on meta-val: D_test from the same environment or
from the task's other environment? (the MandRIL issue's d_test switch).

Trains MandRIL twice on one config, identical but for `d_test`, then adapts each
run's best checkpoint on the meta-val tasks and prints the hard-policy EVD in the
held-out environment (mean +- 95% CI) for each number of demos, at the step count
that is best on meta-val and after `inner_steps` steps (the meta-trained rule).

    .venv/bin/python experiments/spriteworld/compare_d_test.py            # cpu config
"""

import argparse
import json
import time
from pathlib import Path

from jmandril import config, evaluate, methods, train
from jmandril.envs.spriteworld import dataset
from jmandril.io import write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/spriteworld")
    parser.add_argument("--out", default="runs/spriteworld-cpu/d_test")
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--demos", default="1,5,20")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config key for both runs (VALUE is JSON)")
    args = parser.parse_args()
    overrides = config.parse_overrides(args.set)
    t0 = time.perf_counter()
    if not Path(args.data).exists():
        dataset.generate(args.data, seed=0)
    val = methods.to_device(dataset.load_split(args.data, "meta_val"))
    results = {}
    for d_test in ("same_env", "other_env"):
        cfg = config.load(args.config, **{**overrides, "d_test": d_test})
        run = Path(args.out) / d_test
        if not (run / "summary.json").exists():  # else train() checks and reuses it
            print(f"training MandRIL with d_test={d_test} into {run}")
        train.train("mandril", cfg, data_dir=args.data, out=str(run),
                    resume=(run / "run.json").exists(), config_name=args.config)
        _, cfg, params = train.load_params(str(run), "best")
        for n in (int(x) for x in args.demos.split(",")):
            results[f"{d_test}/{n}"] = {
                "d_test": d_test, **evaluate.meta_val_scores("mandril", cfg, params, val, n)}
    write_json(Path(args.out) / "compare.json", results)
    print(f"\nmeta-val hard EVD in the held-out environment ({args.config} config)")
    print(f"{'d_test':>10} {'demos':>5} {'prior':>12} {'k inner':>12} {'best step':>16}")
    for r in results.values():
        fmt = "{:6.2f}+-{:4.2f}".format
        print(f"{r['d_test']:>10} {r['demos']:>5} {fmt(*r['evd_prior'])} "
              f"{fmt(*r['evd_inner_steps'])} {fmt(*r['evd_best_step'])} @{r['best_step']:<2}")
    print(json.dumps({"seconds": round(time.perf_counter() - t0)}))


if __name__ == "__main__":
    main()
