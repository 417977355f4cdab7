"""Runs in a subprocess with 8 forced CPU devices (see test_parallel.py).

    XLA_FLAGS=--xla_force_host_platform_device_count=8 python multidevice_check.py DATA OUT

Trains MandRIL and a baseline for a few steps on 1 and on 8 devices, and across a
resume from 8 devices to 1 and from 1 to 8; prints one JSON line with the largest
differences between the runs' final parameters and optimiser states.
"""

import json
import os
import sys

import jax
import numpy as np

from jmandril import config, train
from jmandril.envs.spriteworld import methods

CFG = dict(spriteworld={"widths": [4, 4, 4, 4]}, batch_size=8, meta_steps=4, eval_every=4,
           checkpoint_every=2, val_tasks=4, inner_lr=0.05, outer_lr=0.01, task_chunk=2)


def leaves(run):
    _, _, state = train.load_state(run, "latest")
    return [np.asarray(x, np.float64) for x in
            jax.tree_util.tree_leaves((state["params"], state["opt_state"]))]


def max_diff(a, b):
    return max(float(np.abs(x - y).max()) for x, y in zip(leaves(a), leaves(b), strict=True))


def main(data, out):
    assert jax.device_count() == 8, jax.devices()
    result = {}
    for method in ("mandril", "pretrain"):
        cfg = config.from_dict(CFG)
        runs = {}
        for name, first, then in (("one", 1, None), ("eight", 8, None),
                                  ("eight_then_one", 8, 1), ("one_then_eight", 1, 8)):
            run = f"{out}/{method}-{name}"
            if then is None:
                train.train(method, cfg, data_dir=data, out=run, progress=False, devices=first)
            else:
                train.train(method, cfg, data_dir=data, out=run, progress=False, devices=first,
                            stop_after=2)
                train.train(method, cfg, data_dir=data, out=run, progress=False, devices=then,
                            resume=True)
            runs[name] = run
        result[method] = {name: max_diff(runs["one"], run) for name, run in runs.items()
                          if name != "one"}
        # How far training moved the parameters: the differences above must be tiny
        # beside it for the comparison to mean anything.
        init = methods.init_params(method, cfg, jax.random.fold_in(jax.random.key(cfg.seed), 0))
        _, _, final = train.load_state(runs["one"], "latest")
        result[method]["moved"] = max(
            float(np.abs(np.asarray(x) - np.asarray(y)).max()) for x, y in zip(
                jax.tree_util.tree_leaves(init), jax.tree_util.tree_leaves(final["params"]),
                strict=True))
    try:
        train.train("mandril", config.from_dict(CFG), data_dir=data, out=f"{out}/three",
                    progress=False, devices=3)
        result["three_devices_error"] = ""
    except ValueError as err:
        result["three_devices_error"] = str(err)
    result["three_devices_left_a_run_dir"] = os.path.exists(f"{out}/three")
    print(json.dumps(result))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
