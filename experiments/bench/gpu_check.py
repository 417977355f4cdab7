"""The GPU check: one prepared run, under 5 minutes on a one-GPU machine, that prints

  - the paper-config MandRIL meta-step (batch 16; 1 and 3 inner steps) in ms, with the
    compile time apart, and the device's peak memory;
  - the loss of the first 50 paper-config training steps (a small generated data set);
  - the same for houses_paper: its meta-step (16 environments, 3 inner steps) and the
    loss of its first 50 training steps (the `small` preset: 12 x 12 houses).

    bash experiments/bench/gpu_check.sh [--dry-run] [--out FILE.json]

`--dry-run` runs every part at toy size on whatever backend there is (the slow test tier
runs it on the CPU), so that the script is known to work before a GPU is lent.
Everything is written under a temporary directory, removed at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax


def _peak_memory() -> int | None:
    """Peak bytes in use on the first device since the process started (None where the
    backend does not say: XLA:CPU)."""
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _mib(n: int | None) -> str:
    return "n/a (the backend does not report it)" if n is None else f"{n / 2**20:.0f} MiB"


def _train_losses(config: str, overrides: dict, data: Path, out: Path) -> dict:
    """Trains MandRIL with `config` (+ overrides) and prints and returns its losses."""
    from jmandril import config as config_lib
    from jmandril import train

    cfg = config_lib.load(config, **overrides)
    t0 = time.perf_counter()
    train.train("mandril", cfg, data_dir=str(data), out=str(out), progress=False)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [round(r["loss"], 4) for r in rows if "loss" in r]
    r = {"config": config, "steps": len(losses), "seconds": time.perf_counter() - t0,
         "losses": losses, "peak_bytes": _peak_memory()}
    print(f"{config}, first {len(losses)} training steps ({r['seconds']:.1f} s with the "
          f"compile): loss {losses}", flush=True)
    return r


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dry-run", action="store_true", help="toy sizes, any backend")
    parser.add_argument("--out", default=None, help="also write the figures as JSON here")
    args = parser.parse_args(argv)
    dry = args.dry_run

    from jmandril import bench
    from jmandril.envs import spriteworld as sw
    from jmandril.envs.houses import dataset as houses_dataset

    gpu = jax.default_backend() != "cpu"
    report = {"date": time.strftime("%Y-%m-%d"), "backend": jax.default_backend(),
              "device": str(jax.devices()[0]),
              "device_kind": getattr(jax.devices()[0], "device_kind", "?"),
              "jax": jax.__version__, "dry_run": dry}
    print(f"device: {report['device_kind']} ({report['backend']}), jax {jax.__version__}"
          + (", dry run (toy sizes)" if dry else ""), flush=True)
    start = time.perf_counter()

    # 1. The paper-config meta-step: batch 16, the full-width CNN.
    tasks, widths = (2, (8, 8, 4, 4)) if dry else (16, (256, 128, 64, 64))
    report["meta_step"] = []
    for inner in (1, 3):
        r = bench.bench_meta_step(tasks=tasks, inner_steps=inner, widths=widths,
                                  task_map="vmap" if gpu else "unroll",
                                  chunk=0 if gpu else 4, repeats=2 if dry else 5)
        r["peak_bytes"] = _peak_memory()
        report["meta_step"].append(r)
        print(f"meta-step, {tasks} tasks, {inner} inner step(s): {1e3 * r['median_s']:.1f} ms "
              f"(compile {r['compile_s']:.1f} s); peak memory so far {_mib(r['peak_bytes'])}",
              flush=True)

    steps = 2 if dry else 50
    with tempfile.TemporaryDirectory(prefix="jmandril-gpu-check-") as tmp:
        tmp = Path(tmp)
        # 2. The first paper-config SpriteWorld training steps, on a small generated set.
        sizes = ({"meta_train": 12, "meta_val": 4, "test_new_positions": 4,
                  "test_new_sprites": 4} if dry else
                 {"meta_train": 64, "meta_val": 16, "test_new_positions": 4,
                  "test_new_sprites": 4})
        t0 = time.perf_counter()
        sw.generate(tmp / "sw", seed=0, sizes=sizes, num_demos=4 if dry else 40,
                    progress=False)
        print(f"SpriteWorld data ({sizes['meta_train']} meta-train tasks): "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
        overrides = dict(meta_steps=steps, eval_every=steps, checkpoint_every=steps,
                         val_tasks=4 if dry else 16)
        if dry:
            overrides.update(batch_size=4, spriteworld={"widths": [4, 4, 4, 4]})
        report["spriteworld_train"] = _train_losses("paper", overrides, tmp / "sw",
                                                    tmp / "sw-run")

        # 3. houses_paper: its meta-step, and its first training steps.
        r = bench.bench_houses(size=9 if dry else 12, tasks=2 if dry else 16,
                               inner_steps=1 if dry else 3, repeats=1 if dry else 3,
                               dense=False)
        report["houses_meta_step"] = r
        print("houses_paper meta-step: " + ", ".join(
            f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items()
            if k.endswith(("_s", "_ms", "tasks", "inner_steps"))), flush=True)
        t0 = time.perf_counter()
        preset = "tiny" if dry else "small"
        houses_dataset.generate(tmp / "houses", seed=0, preset=preset, progress=False)
        print(f"Houses data (preset {preset}): {time.perf_counter() - t0:.1f} s", flush=True)
        overrides = dict(meta_steps=steps, eval_every=steps, checkpoint_every=steps,
                         val_tasks=2 if dry else 4)
        if dry:
            overrides.update(batch_size=2, task_chunk=2, inner_steps=1)
        report["houses_train"] = _train_losses("houses_paper", overrides, tmp / "houses",
                                               tmp / "houses-run")

    report["peak_bytes"] = _peak_memory()
    report["seconds"] = time.perf_counter() - start
    print(f"peak device memory {_mib(report['peak_bytes'])}; the check took "
          f"{report['seconds']:.0f} s", flush=True)
    if args.out:
        from jmandril.io import write_json

        write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
