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
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"jmandril {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
