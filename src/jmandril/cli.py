"""The `jmandril` command line: `jmandril <command> ...`; `--help` on each."""

from __future__ import annotations

import argparse
import sys


def _bench_planner(args: argparse.Namespace) -> None:
    from jmandril import bench

    result = bench.bench_planner(
        tasks=args.tasks, repeats=args.repeats, imitation_occupancy=args.imitation_occupancy
    )
    bench.print_result(result, args.json)


def _demo_planner(args: argparse.Namespace) -> None:
    from jmandril import demo

    demo.planner_demo(out=args.out, seed=args.seed)


def _data_spriteworld(args: argparse.Namespace) -> None:
    import time

    from jmandril.envs.spriteworld import dataset

    sizes = {
        "meta_train": args.train_tasks,
        "meta_val": args.val_tasks,
        "test_new_positions": args.test_tasks,
        "test_new_sprites": args.test_tasks,
    }
    t0 = time.perf_counter()
    print(f"generating SpriteWorld (seed {args.seed}) into {args.out}")
    dataset.generate(args.out, seed=args.seed, sizes=sizes, num_demos=args.demos)
    print(f"done in {time.perf_counter() - t0:.1f} s")


def _show_spriteworld(args: argparse.Namespace) -> None:
    from jmandril.envs.spriteworld import show

    show.show_dataset(args.data, args.out, split=args.split, tasks=args.tasks)
    print(f"wrote {args.out}")


def _show_sprites(args: argparse.Namespace) -> None:
    from jmandril.envs.spriteworld import show

    show.show_sprites(args.out)
    print(f"wrote {args.out}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jmandril", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    bench = commands.add_parser("bench", help="benchmarks that print figures")
    bench_cases = bench.add_subparsers(dest="case", required=True)
    planner = bench_cases.add_parser(
        "planner", help="soft value iteration + visitations, 400 states, 8 actions, T=15"
    )
    planner.add_argument("--tasks", type=int, default=1000, help="batch size of the vmap")
    planner.add_argument("--repeats", type=int, default=20)
    planner.add_argument(
        "--imitation-occupancy",
        default=None,
        metavar="NPY",
        help="imitation's D [T+1,S] from imitation_solver.py --save-occupancy, to compare",
    )
    planner.add_argument("--json", action="store_true", help="print one JSON line")
    planner.set_defaults(func=_bench_planner)

    data = commands.add_parser("data", help="generate data sets")
    data_envs = data.add_subparsers(dest="env", required=True)
    sw = data_envs.add_parser("spriteworld", help="SpriteWorld meta-train/val/test tasks")
    sw.add_argument("--out", required=True, help="directory to create (must not exist)")
    sw.add_argument("--seed", type=int, default=0)
    sw.add_argument("--train-tasks", type=int, default=1000)
    sw.add_argument("--val-tasks", type=int, default=32)
    sw.add_argument("--test-tasks", type=int, default=32, help="per test split")
    sw.add_argument("--demos", type=int, default=40, help="demos per environment")
    sw.set_defaults(func=_data_spriteworld)

    show = commands.add_parser("show", help="draw pictures")
    show_what = show.add_subparsers(dest="what", required=True)
    show_sw = show_what.add_parser("spriteworld", help="example tasks of a data set")
    show_sw.add_argument("data", help="data set directory")
    show_sw.add_argument("--out", required=True, help="PNG to write")
    show_sw.add_argument("--split", default="meta_val")
    show_sw.add_argument("--tasks", type=int, default=4)
    show_sw.set_defaults(func=_show_spriteworld)
    show_sprites = show_what.add_parser("sprites", help="the sprite sheet")
    show_sprites.add_argument("--out", required=True, help="PNG to write")
    show_sprites.set_defaults(func=_show_sprites)

    demo = commands.add_parser("demo", help="small self-contained demonstrations")
    demo_cases = demo.add_subparsers(dest="case", required=True)
    demo_planner = demo_cases.add_parser("planner", help="plan on a toy grid, draw a PNG")
    demo_planner.add_argument("--out", default="runs/planner-demo")
    demo_planner.add_argument("--seed", type=int, default=0)
    demo_planner.set_defaults(func=_demo_planner)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError) as err:
        print(f"jmandril {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
