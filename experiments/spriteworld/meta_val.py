"""Scores MandRIL runs on meta-val (for choosing hyper-parameters without touching the
meta-test splits): hard EVD in the held-out environment after adapting each run's best
checkpoint on 1 and 5 demos, at the best step count, after the meta-trained inner
steps, and of the prior (`--gaps`: and how those rewards rank the cell classes, and
where their hard-optimal policies spend their steps).

    .venv/bin/python experiments/spriteworld/meta_val.py runs/a runs/b [--demos 1,5] [--gaps]
        [--lr 3e-4,1e-3] [--worst 8] [--data DIR] [--adapt-start init]

`--data` may name a larger validation set made for this (e.g. `jmandril data spriteworld
--out data/spriteworld-val160 --seed 1 --val-tasks 160 ...`: a different seed, so none
of its tasks is a meta-test task), to see the tail that 32 tasks hide.
"""

import argparse

from jmandril import config, evaluate, methods, train
from jmandril.envs.spriteworld import dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="MandRIL run directories")
    parser.add_argument("--data", default="data/spriteworld")
    parser.add_argument("--demos", default="1,5")
    parser.add_argument("--gaps", action="store_true",
                        help="also print how the test environment's learned reward ranks "
                             "goal, obstacle and grass cells against dirt")
    parser.add_argument("--worst", type=int, default=0,
                        help="also print the N worst tasks at the best step: EVD before "
                             "and after, the demos' states on the goal, where the hard "
                             "policy goes, and the goal's and obstacles' reward minus dirt's")
    parser.add_argument("--lr", default="",
                        help="comma-separated SGD step sizes to adapt at (default: each "
                             "run's inner_lr)")
    parser.add_argument("--adapt-start", choices=evaluate.ADAPT_STARTS, default="demos",
                        help="the adaptation loss's start distribution: the demos' own "
                             "starts (default, their likelihood) or the environment's "
                             "(init; `evaluate.adapt_target`)")
    args = parser.parse_args()
    if args.worst < 0:
        parser.error(f"--worst must be >= 0, got {args.worst}")
    try:
        rates = [float(x) for x in args.lr.split(",")] if args.lr else [None]
    except ValueError as err:
        parser.error(f"--lr takes comma-separated numbers ({err})")
    if args.lr and config.bad_step_sizes(rates):
        parser.error(f"--lr takes distinct step sizes > 0, got {args.lr}")
    val = methods.to_device(dataset.load_split(args.data, "meta_val"))
    fmt = "{:6.2f}+-{:4.2f}".format
    for run in args.runs:
        method, cfg, params = train.load_params(run, "best")
        if method != "mandril":
            raise SystemExit(f"{run} is a {method} run; this scores MandRIL runs.")
        for n, lr in ((int(x), lr) for x in args.demos.split(",") for lr in rates):
            r = evaluate.meta_val_scores(method, cfg, params, val, n, lr, args.adapt_start)
            rate = f"  lr={lr:g}" if lr is not None else ""
            print(f"{run}  demos={n}{rate}  best step {fmt(*r['evd_best_step'])}"
                  f" @{r['best_step']:<2}"
                  f"  after {cfg.inner_steps} step(s) {fmt(*r['evd_inner_steps'])}"
                  f"  prior {fmt(*r['evd_prior'])}", flush=True)
            print(f"{'':>{len(run)}}  tasks={val.num_tasks}  best step: median "
                  f"{r['evd_best_step_median']:.2f}  worst {r['evd_best_step_max']:.2f}  "
                  f"above {evaluate.TAIL_EVD:g}: {r['tail_best_step']:.1%}", flush=True)
            t = r["per_task"]
            worst = sorted(range(val.num_tasks), key=lambda i: -t["evd_best_step"][i])
            for i in worst[:args.worst]:
                print(f"    task {i:3d}: EVD {t['evd_prior'][i]:5.1f} -> "
                      f"{t['evd_best_step'][i]:5.1f};"
                      f" demos on the goal {t['demo_goal_steps'][i]:2d} states; hard policy"
                      f" on goal {t['goal_steps'][i]:4.1f}, obstacles {t['obstacle_steps'][i]:4.1f}"
                      f" steps; reward minus dirt's: goal {t['goal_gap'][i]:+.2f},"
                      f" obstacles {t['obstacle_gap'][i]:+.2f}", flush=True)
            if args.gaps:
                for when in ("prior", "best_step"):
                    g = r[f"gaps_{when}"]
                    print(f"    {when:>9}: reward minus dirt's: goal {g['goal']:+.2f}"
                          f"  obstacle {g['obstacle']:+.2f}  grass {g['grass']:+.2f}"
                          f"  (true +1 / -7 / -1); an obstacle cell above dirt in"
                          f" {g['obstacle_above_dirt']:.0%} of tasks", flush=True)
                    st = r[f"steps_{when}"]
                    print(f"    {'':>9}  its hard policy's steps on goal {st['goal']:.2f}"
                          f"  obstacle {st['obstacle']:.2f}  grass {st['grass']:.2f}"
                          f"  dirt {st['dirt']:.2f} (of 15)", flush=True)
                print(f"    best step with every obstacle cell capped below the reward's "
                      f"lowest other cell: {fmt(*r['evd_best_step_obstacles_capped'])}",
                      flush=True)


if __name__ == "__main__":
    main()
