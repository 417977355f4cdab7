"""What drives a MandRIL mean: its worst tasks on one split, where their adapted
rewards' hard policies spend their steps, and their EVD with the obstacles capped
(`evaluate.evd_obstacles_capped`, a diagnosis that uses the true labels), what their
demos showed (states on the goal) and whether an obstacle's best cell beats dirt before
and after adapting; and, from a results.json, the per-task comparison with another
method at the picked step.

    .venv/bin/python experiments/spriteworld/worst_tasks.py runs/spriteworld-cpu/mandril \
        --results runs/spriteworld-cpu/eval-all --split test_new_positions --demos 1
"""

import argparse

import numpy as np

from jmandril import evaluate, methods, report, train
from jmandril.envs.spriteworld import dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a MandRIL run directory")
    parser.add_argument("--results", required=True, help="its results.json (or directory)")
    parser.add_argument("--data", default="data/spriteworld")
    parser.add_argument("--split", default="test_new_positions", choices=report.TEST_SPLITS)
    parser.add_argument("--demos", type=int, default=1)
    parser.add_argument("--name", default="mandril",
                        help="the run's name in the results (mandril:RUN for several runs)")
    parser.add_argument("--against", default="scratch")
    parser.add_argument("--worst", type=int, default=3)
    args = parser.parse_args()
    if args.worst < 1:
        parser.error(f"--worst must be at least 1, got {args.worst}")
    try:
        results = report.load_results(args.results)
        mine, other = (report.per_task(results, m, args.split, args.demos)
                       for m in (args.name, args.against))
    except (OSError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None
    method, cfg, params = train.load_params(args.run, "best")
    if method != "mandril":
        raise SystemExit(f"error: {args.run} is a {method} run; this looks at MandRIL runs.")
    name = args.name
    picks = results["methods"][name]
    step = picks["chosen_steps"][str(args.demos)]
    lr = picks.get("chosen_lr", {}).get(str(args.demos), cfg.inner_lr)  # older: inner_lr
    print(f"{args.split}, {args.demos} demo(s), step size {lr:g}, step {step}: "
          f"{name} median {np.median(mine):.2f}"
          f", {args.against} median {np.median(other):.2f}; {name} lower on "
          f"{(mine < other).sum()} of {len(mine)} tasks")
    split = dataset.load_split(args.data, args.split)
    scores = evaluate.adapt_and_score(method, cfg, params, methods.to_device(split),
                                      num_demos=args.demos, steps=step, lr=lr,
                                      keep_rewards=True)
    reward, evd = scores["reward_test"][:, step], scores["evd_test_hard"][:, step]
    cost, init = np.asarray(split.cost[:, 1]), np.asarray(split.init[:, 1])
    steps = evaluate.hard_policy_steps(reward, cost, init)
    capped = evaluate.evd_obstacles_capped(reward, cost, init)
    # What the demos showed (states on the goal) and whether an obstacle's best cell
    # beat dirt before and after adapting (test environment).
    goal_train = np.asarray(split.unit_cells[:, 0, 0])  # [N, S]
    demos = np.asarray(split.demo_states[:, 0, : args.demos])  # [N, n, T+1]
    demo_goal = np.take_along_axis(goal_train[:, None], demos, axis=-1).sum((1, 2))
    cells = np.asarray(split.unit_cells[:, 1])
    margin = {when: evaluate.unit_margins(r, cost, cells)  # [N, 3]
              for when, r in (("prior", scores["reward_test"][:, 0]), ("adapted", reward))}
    print(f"mean hard EVD {evd.mean():.2f} (results.json: {mine.mean():.2f}); "
          f"with the obstacles capped {capped.mean():.2f}")
    for i in np.argsort(evd)[::-1][: args.worst]:
        print(f"  task {i:2d}: EVD {evd[i]:5.1f}; hard policy's steps on goal "
              f"{steps['goal'][i]:.2f}, on obstacles {steps['obstacle'][i]:.2f}; "
              f"capped {capped[i]:.1f}; demos' states on the goal {demo_goal[i]}; an "
              f"obstacle above dirt: prior {margin['prior'][i, 1:].max() > 0}, adapted "
              f"{margin['adapted'][i, 1:].max() > 0}")
        # The prior's best obstacle: its unit, size and margin over dirt.
        k = 1 + int(np.argmax(margin["prior"][i, 1:]))
        print(f"           the prior's best obstacle: unit {split.units[i, k]} "
              f"({cells[i, k].sum()} cells), its best cell {margin['prior'][i, k]:+.2f} "
              f"against the mean dirt cell")


if __name__ == "__main__":
    main()
