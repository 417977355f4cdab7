"""The `jmandril` command line: `jmandril <command> ...`; `--help` on each."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from jmandril.config import TRAINED, available

TRAINABLE = tuple(dict.fromkeys(m for methods in TRAINED.values() for m in methods))
SHIPPED = available()


def _bench_planner(args: argparse.Namespace) -> None:
    from jmandril import bench

    result = bench.bench_planner(
        tasks=args.tasks, repeats=args.repeats, imitation_occupancy=args.imitation_occupancy,
        chunk=args.chunk,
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


def _data_houses(args: argparse.Namespace) -> None:
    import time

    from jmandril.envs.houses import dataset

    preset = "small" if args.small else args.preset
    print(f"generating Houses ({preset} preset, seed {args.seed}) into {args.out}")
    t0 = time.perf_counter()
    manifest = dataset.generate(args.out, seed=args.seed, preset=preset)
    print(f"done in {time.perf_counter() - t0:.1f} s: " + ", ".join(
        f"{k} {v['num_envs']} ({v['pick']} PICK, expert success {100 * v['expert_success']:.1f}%)"
        for k, v in manifest["splits"].items()))


def _show_houses(args: argparse.Namespace) -> None:
    from jmandril.envs.houses import show

    show.show_environment(args.data, args.out, split=args.split, env=args.env,
                          state=args.state)


def _show_spriteworld(args: argparse.Namespace) -> None:
    from jmandril.envs.spriteworld import show

    show.show_dataset(args.data, args.out, split=args.split, tasks=args.tasks)
    print(f"wrote {args.out}")


def _show_rewards(args: argparse.Namespace) -> None:
    from jmandril import report

    report.plot_rewards(args.run, args.data, args.out, split=args.split, tasks=args.tasks,
                        demos=args.demos, conditional=args.conditional)
    print(f"wrote {args.out}")


def _serve(args: argparse.Namespace) -> None:
    from jmandril import serve

    serve.serve(args.run, args.data, port=args.port, which=args.checkpoint)


def _show_sprites(args: argparse.Namespace) -> None:
    from jmandril.envs.spriteworld import show

    show.show_sprites(args.out)
    print(f"wrote {args.out}")


def _bench_houses(args: argparse.Namespace) -> None:
    from jmandril import bench

    result = bench.bench_houses(size=args.size, tasks=args.tasks, inner_steps=args.inner_steps,
                                repeats=args.repeats, dense=not args.no_dense)
    bench.print_result(result, args.json)


def _bench_meta_step(args: argparse.Namespace) -> None:
    if args.devices is not None and not args.devices.strip():
        raise ValueError("--devices takes comma-separated counts such as 1,2,4,8, got ''.")
    if args.devices:
        try:
            counts = [int(n) for n in args.devices.split(",")]
        except ValueError:
            raise ValueError(f"--devices takes comma-separated counts such as 1,2,4,8, "
                             f"got {args.devices!r}.") from None
        if min(counts) < 1:
            raise ValueError(f"--devices counts must be >= 1, got {args.devices!r}.")
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_force_host_platform_device_count" not in flags:
            # Only the CPU platform reads this, and only before JAX starts: on a CPU
            # machine it makes max(counts) "devices" that share the cores.
            os.environ["XLA_FLAGS"] = (
                f"{flags} --xla_force_host_platform_device_count={max(counts)}").strip()
        from jmandril import bench

        for k in args.inner_steps:
            result = bench.bench_meta_step_devices(
                counts, tasks=args.tasks, inner_steps=k, demos=args.demos,
                repeats=args.repeats, task_map=args.task_map, chunk=args.chunk,
                widths=args.widths)
            bench.print_result(result, args.json)
        return
    from jmandril import bench

    for k in args.inner_steps:
        result = bench.bench_meta_step(tasks=args.tasks, inner_steps=k, demos=args.demos,
                                       repeats=args.repeats, task_map=args.task_map,
                                       chunk=args.chunk or None, widths=args.widths)
        bench.print_result(result, args.json)


def _bench_floor(args: argparse.Namespace) -> None:
    from jmandril import bench

    bench.print_result(bench.bench_floor(config=args.config, size=args.size,
                                         repeats=args.repeats), args.json)


def _bench_batching(args: argparse.Namespace) -> None:
    from jmandril import bench

    methods = tuple(args.methods.split(",")) if args.methods else None
    result = bench.bench_batching(config=args.config, methods_=methods, tasks=args.tasks,
                                  repeats=args.repeats)
    if args.json:
        bench.print_result(result, True)
        return
    print(f"{result['device']}, config {result['config']}: task_map {result['task_map']!r}, "
          f"task_chunk {result['task_chunk']} against vmap over every task")
    print(f"{'method':>10} {'train step s (config / vmap)':>30} {'x':>6} "
          f"{'adapt s, ' + str(result['adapt_tasks']) + ' tasks (config / vmap)':>40} {'x':>6}")
    for r in result["by_method"]:
        adapt = ("-", "-")
        if "adapt_s_vmap" in r:
            adapt = (f"{r['adapt_s_config']:.3f} / {r['adapt_s_vmap']:.3f}",
                     f"{r['adapt_speedup']:.2f}")
        train = f"{r['train_step_s_config']:.3f} / {r['train_step_s_vmap']:.3f}"
        print(f"{r['method']:>10} {train:>30} {r['train_speedup']:>6.2f} {adapt[0]:>40} "
              f"{adapt[1]:>6}")


def _default_data(env: str) -> str:
    """The family's own default data directory (`Family.default_data`)."""
    from jmandril import family

    return family.get(env).default_data


def _train(args: argparse.Namespace) -> None:
    from jmandril import config, parallel

    if args.coordinator or args.num_processes > 1:
        # Before anything else touches JAX: the run then spans every process's devices.
        if not args.coordinator or args.process_id is None:
            raise ValueError("several processes need --coordinator HOST:PORT, "
                             "--num-processes N and --process-id I.")
        parallel.initialize(args.coordinator, args.num_processes, args.process_id)
    from jmandril import train

    overrides = config.parse_overrides(args.set)
    if args.meta_steps is not None:
        if overrides.get("meta_steps", args.meta_steps) != args.meta_steps:
            raise config.ConfigError(f"--meta-steps {args.meta_steps} and --set meta_steps="
                                     f"{overrides['meta_steps']} disagree; give one.")
        overrides["meta_steps"] = args.meta_steps
    cfg = config.load(args.config, **overrides)
    data = args.data or _default_data(cfg.env)
    summary = train.train(args.method, cfg, data_dir=data, out=args.out,
                          resume=args.resume, config_name=args.config, devices=args.devices)
    if jax_process_index() == 0:
        print(train_summary_text(summary, args.out, data))


def train_summary_text(summary: dict, out: str, data: str) -> str:
    """What `jmandril train` prints when it ends: the best checkpoint and its score,
    where the run and its logs are, and how to evaluate it."""
    key = next((k for k in summary if k.startswith("best_") and k != "best_step"), None)
    stopped = (f", stopped early at step {summary['stopped_early']} (patience)"
               if "stopped_early" in summary else "")
    devices = summary.get("devices", 1)
    where = (f" on {devices} device{'s' if devices != 1 else ''}"
             + (f" ({summary['processes']} processes)" if summary.get("processes", 1) > 1
                else ""))
    lines = [f"trained {summary['method']} for {summary['finished_step']} of "
             f"{summary['steps']} steps{stopped}{where} in {summary.get('seconds', 0):.0f} s."]
    if key is not None:
        lines.append(f"best checkpoint: step {summary.get('best_step', '?')}, "
                     f"{key[len('best_'):]} {summary[key]:.3f} (lower is better)")
    lines += [f"run: {out}  (metrics.jsonl; TensorBoard: tensorboard --logdir {out}/tb)",
              f"evaluate it: jmandril evaluate {out} --data {data} --out {out}-eval"]
    return "\n".join(lines)


def jax_process_index() -> int:
    import jax

    return jax.process_index()


def _evaluate(args: argparse.Namespace) -> None:
    from pathlib import Path

    from jmandril import config, evaluate, report

    demos = None if args.demos is None else _counts(args.demos, "--demos")
    baseline_cfg = config.load(args.scratch_config) if args.scratch_config else None
    rates = {}
    for flag in ("adapt_lrs", "scratch_lrs"):
        text = getattr(args, flag)
        try:
            rates[flag] = None if text is None else [float(x) for x in text.split(",")]
        except ValueError:
            raise ValueError(f"--{flag.replace('_', '-')} takes comma-separated step sizes, "
                             f"got {text!r}") from None
    if args.eval_envs < 0:
        raise ValueError(f"--eval-envs must be >= 0 (0: every environment), got "
                         f"{args.eval_envs}.")
    out = Path(args.out)  # evaluate_runs checks it before anything loads
    env = _runs_env(args.runs, baseline_cfg)
    data = args.data or _default_data(env)
    results = evaluate.evaluate_runs(
        args.runs, data_dir=data, out=args.out, demos=demos, baselines=not args.no_scratch,
        baseline_config=baseline_cfg, seed=args.seed, eval_limit=args.eval_envs, **rates)
    if env == "houses":
        names = list(results["methods"]) + ["expert", "zero_reward"]
        tab = report.houses_table([results], names)
        from jmandril.io import write_text

        write_text(out / "results.md", report.houses_markdown(tab))
        report.plot_houses({m: tab[m] for m in results["methods"]}, out / "houses_success.png",
                           foot=report.footer(results))
        print(report.houses_markdown(tab))
        print(f"wrote {out}/results.json, results.csv, results.md, houses_success.png")
        return
    print(report.table(results))
    # Paired against the first MandRIL run (named "mandril:RUN" where there are several).
    mandril = next((name for name, per in results["methods"].items()
                    if per["method"] == "mandril"), None)
    if mandril is not None and len(results["methods"]) > 1:
        print(report.paired_table(results, against=mandril))
    print(report.picks(results))
    print(report.table(results, "evd_train_hard"))
    print(report.LEGEND)
    for env_name in ("test", "train"):
        report.plot(results, f"{args.out}/evd_{env_name}_env.png", metric_env=env_name)
    report.plot(results, f"{args.out}/evd_test_env_soft.png", metric_env="test", kind="soft")
    print(f"wrote {args.out}/results.json, results.csv, evd_test_env.png, evd_train_env.png, "
          "evd_test_env_soft.png")


def _counts(text: str, flag: str) -> list[int]:
    try:
        counts = [int(n) for n in text.split(",")]
    except ValueError:
        raise ValueError(f"{flag} takes comma-separated counts such as 1,5,20, got "
                         f"{text!r}.") from None
    if not counts or min(counts) < 1:
        raise ValueError(f"{flag} counts must be >= 1, got {text!r}.")
    return counts


def _runs_env(runs: list[str], baseline_cfg) -> str:
    """The environment of the runs (read from their run.json), before anything loads."""
    import json
    from pathlib import Path

    envs = set()
    for run in runs:
        path = Path(run) / "run.json"
        try:
            envs.add(json.loads(path.read_text())["config"].get("env", "spriteworld"))
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            raise ValueError(f"{run} is not a jmandril run directory (no readable "
                             "run.json).") from None
    if len(envs) > 1:
        raise ValueError(f"the runs are of several environments ({', '.join(sorted(envs))}); "
                         "evaluate one environment at a time.")
    if envs and baseline_cfg is not None and baseline_cfg.env not in envs:
        raise ValueError(f"--scratch-config is a {baseline_cfg.env} config and the runs are "
                         f"{envs.pop()} runs; give a config of their environment.")
    return envs.pop() if envs else (baseline_cfg.env if baseline_cfg else "spriteworld")


def _table(args: argparse.Namespace) -> None:
    from jmandril import report

    if args.page:
        written = report.write_page(args.results, args.page,
                                    f"jmandril table {args.results} --page {args.page}")
        print("wrote " + ", ".join(map(str, written)))
        return
    results = report.load_results(args.results)
    text = []
    try:  # every table is made before any is printed: an error leaves no partial output
        for metric in args.metric.split(","):
            text.append(report.table(results, metric, markdown=args.markdown))
            if args.paired:
                text.append(("\n" if args.markdown else "")
                            + report.paired_table(results, metric, against=args.paired,
                                                  markdown=args.markdown))
            if args.markdown:
                text.append("")
        if args.picks:
            text.append(report.picks(results))
    except ValueError as err:  # said of these results: name the file
        raise ValueError(f"{args.results}: {err}") from None
    print("\n".join(text))


class _HELP(argparse.HelpFormatter):
    """Every option's help ends with its default, where it has one."""

    def _get_help_string(self, action):
        text = action.help or ""
        # `is`, not `in`: 0 == False, and a default of 0 is still worth showing.
        if (action.required or any(action.default is v for v in (None, False, argparse.SUPPRESS))
                or "default" in text or not action.option_strings):
            return text
        default = action.default
        if isinstance(default, list):
            default = " ".join(map(str, default))
        return f"{text} (default: {default})"


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose help shows defaults; its subcommands' parsers are too."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HELP)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        # One line, like every other error (the usage is one `--help` away).
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


INT32_MAX = 2**31 - 1  # counts and seeds become int32 arrays and PRNG seeds


def _at_least(low: int, high: int | None = None):
    """An argparse type: an int >= low (and <= high, else at most INT32_MAX), refused in
    one line that says so."""
    want = f"an int >= {low}" if high is None else f"an int in [{low}, {high}]"

    def parse(text: str) -> int:
        try:
            if not text.isascii():  # int() reads other scripts' digits too
                raise ValueError
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"must be {want}, got {value}")
        if value > INT32_MAX:
            raise argparse.ArgumentTypeError(f"must be {want} and at most {INT32_MAX} (32 "
                                             f"bits), got {value}")
        return value
    parse.__name__ = "count"  # argparse names the type in its messages
    return parse


def _widths(text: str) -> tuple[int, ...]:
    """An argparse type: the reward CNN's four hidden widths, e.g. 64,64,32,32."""
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        widths = ()
    if len(widths) != 4 or min(widths) < 1:
        raise argparse.ArgumentTypeError(f"takes four comma-separated ints >= 1, got {text!r}")
    return widths


_widths.__name__ = "widths"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="jmandril", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    bench = commands.add_parser("bench", help="benchmarks that print figures")
    bench_cases = bench.add_subparsers(dest="case", required=True)
    planner = bench_cases.add_parser(
        "planner", help="soft value iteration + visitations, 400 states, 8 actions, T=15")
    planner.add_argument(
        "--tasks", type=_at_least(1), default=1000, help="number of tasks sharing the dynamics"
    )
    planner.add_argument("--repeats", type=_at_least(1), default=20, help="timed repeats (median)")
    planner.add_argument("--chunk", type=_at_least(1), default=None,
                         help="tasks solved together by the batched planner (default: "
                              "planning.CPU_CHUNK on a CPU, the whole batch elsewhere)")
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
    sw.add_argument("--seed", type=_at_least(0), default=0, help="the data set's seed")
    sw.add_argument("--train-tasks", type=_at_least(1), default=1000, help="meta-train tasks")
    sw.add_argument("--val-tasks", type=_at_least(1), default=32, help="meta-val tasks")
    sw.add_argument("--test-tasks", type=_at_least(1), default=32, help="per test split")
    sw.add_argument("--demos", type=_at_least(1), default=40, help="demos per environment")
    sw.set_defaults(func=_data_spriteworld)

    hs = data_envs.add_parser("houses", help="Houses (the SUNCG stand-in) environments")
    hs.add_argument("--out", required=True, help="directory to create (must not exist)")
    hs.add_argument("--seed", type=_at_least(0), default=0, help="the data set's seed")
    hs.add_argument("--small", action="store_true",
                    help="the test preset (48/12/12), the same as --preset small")
    hs.add_argument("--preset", default="paper", choices=("paper", "cpu", "small", "tiny"),
                    help="paper: 1004/236/173 in 12x12 houses; cpu: 240/48/48 in 9x9 houses "
                         "(the CPU experiment); small: 48/12/12, tiny: 12/4/4 (tests)")
    hs.set_defaults(func=_data_houses)

    show = commands.add_parser("show", help="draw pictures")
    show_what = show.add_subparsers(dest="what", required=True)
    show_h = show_what.add_parser("houses", help="a Houses environment: map, demos, panorama")
    show_h.add_argument("data", help="data set directory")
    show_h.add_argument("--out", required=True, help="PNG to write")
    show_h.add_argument("--split", default="train", choices=["train", "test", "unseen"],
                        help="the split the environment is in")
    show_h.add_argument("--env", type=_at_least(0), default=0, help="the environment's index")
    show_h.add_argument("--state", type=_at_least(0), default=None,
                        help="state whose panorama to draw (default: the first demo's start)")
    show_h.set_defaults(func=_show_houses)
    show_sw = show_what.add_parser("spriteworld", help="example tasks of a data set")
    show_sw.add_argument("data", help="data set directory")
    show_sw.add_argument("--out", required=True, help="PNG to write")
    show_sw.add_argument("--split", default="meta_val", help="the split to draw from")
    show_sw.add_argument("--tasks", type=_at_least(1), default=None,
                         help="how many tasks to draw (default: 4, or all the split holds)")
    show_sw.set_defaults(func=_show_spriteworld)
    show_rw = show_what.add_parser("rewards", help="true cost vs learned rewards of a run")
    show_rw.add_argument("run", help="run directory")
    show_rw.add_argument("--data", default="data/spriteworld", help="SpriteWorld data set")
    show_rw.add_argument("--out", required=True, help="PNG to write")
    show_rw.add_argument("--split", default="test_new_positions", help="the split to draw from")
    show_rw.add_argument("--tasks", type=_at_least(1), default=None,
                         help="how many tasks to draw (default: 3, or all the split holds)")
    show_rw.add_argument("--demos", type=_at_least(1), default=None,
                         help="demos to adapt on (default: 5, or the most a task holds)")
    show_rw.add_argument("--conditional", action="append", default=[], metavar="RUN",
                         help="a democond or lstm run whose reward given the same demos is "
                              "drawn beside (repeatable)")
    show_rw.set_defaults(func=_show_rewards)
    show_sprites = show_what.add_parser("sprites", help="the sprite sheet")
    show_sprites.add_argument("--out", required=True, help="PNG to write")
    show_sprites.set_defaults(func=_show_sprites)

    houses = bench_cases.add_parser(
        "houses", help="the Table 3 net over one house's states, and one Houses meta-step")
    houses.add_argument("--size", type=_at_least(1), default=12,
                        help="house size (12: the paper preset)")
    houses.add_argument("--tasks", type=_at_least(1), default=4,
                        help="environments in the meta-batch")
    houses.add_argument("--inner-steps", type=_at_least(1), default=3, help="inner SGD steps")
    houses.add_argument("--repeats", type=_at_least(1), default=3, help="timed repeats (median)")
    houses.add_argument("--no-dense", action="store_true",
                        help="skip the dense one-hot convolution reference")
    houses.add_argument("--json", action="store_true", help="print one JSON line")
    houses.set_defaults(func=_bench_houses)

    meta = bench_cases.add_parser("meta-step", help="one second-order MandRIL meta-gradient")
    meta.add_argument("--tasks", type=_at_least(1), default=16, help="tasks in the meta-batch")
    meta.add_argument("--inner-steps", type=_at_least(1), nargs="+", default=[1],
                      help="inner SGD steps (one benchmark per value)")
    meta.add_argument("--demos", type=_at_least(1), default=1, help="demos per task")
    meta.add_argument("--widths", type=_widths, default=(256, 128, 64, 64),
                      help="the CNN's four hidden widths (the cpu config's: 64,64,32,32)")
    meta.add_argument("--repeats", type=_at_least(1), default=5, help="timed repeats (median)")
    meta.add_argument("--task-map", default="unroll", choices=["unroll", "vmap", "map"],
                      help="how tasks are batched (`parallel.map_tasks`)")
    meta.add_argument("--chunk", type=_at_least(0), default=4,
                      help="tasks per compiled call (0: the whole batch in one call)")
    meta.add_argument("--devices", default=None, metavar="N,N,...",
                      help="time the data-parallel step on each device count, e.g. 1,2,4,8 "
                           "(on a CPU, that many forced host devices sharing the cores)")
    meta.add_argument("--json", action="store_true", help="print one JSON line")
    meta.set_defaults(func=_bench_meta_step)

    batching = bench_cases.add_parser(
        "batching", help="each method's training step and meta-test adaptation with the "
                         "config's task batching beside vmap")
    batching.add_argument("--config", default="cpu",
                          help="a shipped SpriteWorld config or a JSON file's path")
    batching.add_argument("--methods", default=None,
                          help="comma-separated (default: mandril,pretrain,democond,lstm)")
    batching.add_argument("--tasks", type=_at_least(1), default=32,
                          help="meta-test tasks adapted at once")
    batching.add_argument("--repeats", type=_at_least(1), default=3, help="timed repeats (median)")
    batching.add_argument("--json", action="store_true", help="print one JSON line")
    batching.set_defaults(func=_bench_batching)

    floor = bench_cases.add_parser(
        "floor", help="the machine's float32 peak beside the FLOPs and time of one training, "
                      "adaptation and scoring step")
    floor.add_argument("--config", default="cpu",
                       help="a shipped SpriteWorld config or a JSON file's path")
    floor.add_argument("--size", type=_at_least(64), default=2048,
                       help="the peak matmul's side (size x size @ size x size)")
    floor.add_argument("--repeats", type=_at_least(1), default=5, help="timed repeats (median)")
    floor.add_argument("--json", action="store_true", help="print one JSON line")
    floor.set_defaults(func=_bench_floor)

    tr = commands.add_parser(
        "train", help="train a method on a data set's training split",
        description="Trains a method; OUT gets run.json, metrics.jsonl (loss and validation "
                    "score per step), checkpoints/latest and checkpoints/best (orbax), "
                    "summary.json when done, and TensorBoard logs in OUT/tb (`tensorboard "
                    "--logdir OUT/tb`; pip install 'jmandril[tb]').")
    tr.add_argument("--method", required=True, choices=TRAINABLE,
                    help="SpriteWorld: " + ", ".join(TRAINED["spriteworld"]) + "; Houses (a "
                         "config with env houses): " + ", ".join(TRAINED["houses"]))
    tr.add_argument("--config", default="cpu",
                    help=f"a shipped config ({', '.join(SHIPPED)}) or a JSON file's path")
    tr.add_argument("--out", required=True, help="run directory")
    tr.add_argument("--data", default=None,
                    help="data set (default data/spriteworld, or data/houses-cpu for a "
                         "config with env houses)")
    tr.add_argument("--resume", action="store_true", help="continue a killed run")
    tr.add_argument("--meta-steps", type=_at_least(1), default=None, help="override the config")
    tr.add_argument("--devices", default="1",
                    help="devices sharing each meta-batch: a count or 'auto' (all)")
    tr.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                    help="multi-process run: the address of process 0")
    tr.add_argument("--num-processes", type=_at_least(1), default=1,
                    help="multi-process run: how many processes take part")
    tr.add_argument("--process-id", type=_at_least(0), default=None,
                    help="multi-process run: this process's index in [0, num-processes)")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config key (VALUE is JSON; a section's key is "
                         "SECTION.KEY), e.g. --set spriteworld.d_test=same_env")
    tr.set_defaults(func=_train)

    ev = commands.add_parser(
        "evaluate", help="adapt and score runs on the meta-test splits (SpriteWorld: EVD; "
                         "Houses runs: success rates of every method, Table 5's layout)")
    ev.add_argument("runs", nargs="*", help="run directories")
    ev.add_argument("--data", default=None,
                    help="data set (default data/spriteworld, or data/houses-cpu for Houses runs)")
    ev.add_argument("--demos", default=None,
                    help="comma-separated demo counts to adapt on (default: SpriteWorld "
                         "1,2,3,5,10,20; Houses 5, every demo an environment has)")
    ev.add_argument("--out", required=True,
                    help="directory for results.json, results.csv and the plots")
    ev.add_argument("--no-scratch", action="store_true",
                    help="skip the untrained baselines (learning from scratch; Houses: "
                         "also BC and DAgger)")
    ev.add_argument("--scratch-config", default=None,
                    help="config for the scratch baseline (default: the first run's)")
    ev.add_argument("--adapt-lrs", default=None, metavar="LR,LR,...",
                    help="SpriteWorld: SGD step sizes each gradient method's adaptation tries "
                         "on meta-val (default: the run config's adapt_lrs, else inner_lr)")
    ev.add_argument("--scratch-lrs", default=None, metavar="LR,LR,...",
                    help="SpriteWorld: Adam step sizes scratch tries on meta-val (default: "
                         "the config's scratch_lrs, else scratch_lr)")
    ev.add_argument("--eval-envs", type=_at_least(0), default=0,
                    help="score the first N tasks of each test split (0: all)")
    ev.add_argument("--seed", type=_at_least(0), default=None,
                    help="seed of the untrained baselines' inits (default: the first run's "
                         "config seed)")
    ev.set_defaults(func=_evaluate)

    tb = commands.add_parser(
        "table", help="print the EVD table of a SpriteWorld results.json (any metric)")
    tb.add_argument("results", help="a results.json, or the directory holding it")
    tb.add_argument("--metric", default="evd_test_hard",
                    help="comma-separated, of evd_{train,test}_{hard,soft}")
    tb.add_argument("--markdown", action="store_true",
                    help="GitHub markdown tables (method names spelled out, the lowest method "
                         "mean of each column in bold), as the README's")
    tb.add_argument("--picks", action="store_true",
                    help="also print each method's meta-val-picked step size and step count")
    tb.add_argument("--paired", nargs="?", const="mandril", default=None, metavar="METHOD",
                    help="also print every method minus METHOD (default mandril), "
                         "paired over tasks, with 95%% CIs")
    tb.add_argument("--page", default=None, metavar="PAGE.md",
                    help="write a results page (every table, the picks, the plots found "
                         "beside results.json) instead of printing")
    tb.set_defaults(func=_table)

    sv = commands.add_parser(
        "serve", help="a local page to draw a demo on and see the prior adapt to it")
    sv.add_argument("run", help="a SpriteWorld mandril or pretrain run directory")
    sv.add_argument("--data", default="data/spriteworld", help="its SpriteWorld data set")
    sv.add_argument("--port", type=_at_least(0, 65535), default=8000,
                    help="port on 127.0.0.1 (0: any free one)")
    sv.add_argument("--checkpoint", default="best", choices=["best", "latest"],
                    help="which checkpoint to adapt")
    sv.set_defaults(func=_serve)

    demo = commands.add_parser("demo", help="small self-contained demonstrations")
    demo_cases = demo.add_subparsers(dest="case", required=True)
    demo_planner = demo_cases.add_parser("planner", help="plan on a toy grid, draw a PNG")
    demo_planner.add_argument("--out", default="runs/planner-demo", help="output directory")
    demo_planner.add_argument("--seed", type=_at_least(0), default=0, help="sampling seed")
    demo_planner.set_defaults(func=_demo_planner)
    return parser


def _quiet_closed_loops(hook):
    """An unraisable-exception hook that drops orbax's leftover callbacks: after a failed
    restore, tensorstore still calls into the closed event loop of the restore and each
    call would print a traceback. Anything else goes to `hook`."""
    def unraisable(info):
        if not (isinstance(info.exc_value, RuntimeError)
                and str(info.exc_value) == "Event loop is closed"):
            hook(info)
    return unraisable


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if os.environ.get("JMANDRIL_DEBUG") != "1":
        sys.unraisablehook = _quiet_closed_loops(sys.__unraisablehook__)
    try:
        from jmandril.io import check_output, enable_compile_cache

        enable_compile_cache()  # before any compile: later runs load what this one compiles

        # Output paths are checked before any work: nothing runs toward an unwritable one.
        if getattr(args, "out", None):
            check_output(args.out, "file" if args.command == "show" else "dir")
        if getattr(args, "page", None):
            check_output(args.page, "file", "--page")
        args.func(args)
    except (ValueError, TypeError, OSError, RuntimeError) as err:
        # Bad input, unwritable paths and stopped runs end with one clear line, not a
        # traceback; JMANDRIL_DEBUG=1 shows the traceback, for a bug report.
        if os.environ.get("JMANDRIL_DEBUG") == "1":
            raise
        print(f"jmandril {args.command}: error: {err}", file=sys.stderr)
        if argv is None:  # the program, about to exit (not a caller in this process)
            # The line above is the whole report: orbax's other reads of a damaged
            # checkpoint may still fail in the background (how many depends on timing)
            # and would print tracebacks at exit, as unraisable exceptions or as
            # asyncio's "Task exception was never retrieved".
            sys.unraisablehook = lambda info: None
            logging.getLogger("asyncio").disabled = True
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
