"""Benchmarks: commands that print figures (never timed tests).

Machines here are shared and noisy: compare ratios taken side by side in one run.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import platform
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jmandril import planning
from jmandril.mdp import TabularMDP, grid_mdp


def median_seconds(fn: Callable[[], object], *, repeats: int, warmup: int = 1) -> float:
    """Returns the median wall time of `fn()` (its outputs blocked on) over repeats."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def imitation_reference_mdp(dtype=jnp.float32) -> tuple[TabularMDP, np.ndarray]:
    """Returns the MDP and reward of `shared/peers/imitation_solver.py`.

    20x20 grid, 8 king moves clipped at the border, T = 15, start in state 0,
    reward N(0, 1) per state from numpy seed 0.
    """
    init = np.zeros(400)
    init[0] = 1.0
    mdp = grid_mdp(20, 20, moves=8, horizon=15, init=init, dtype=dtype)
    reward = np.random.default_rng(0).normal(size=400)
    return mdp, reward


def _solve(mdp: TabularMDP, reward: jax.Array) -> jax.Array:
    _, log_policy = planning.soft_value_iteration(mdp, reward)
    return planning.state_visitations(mdp, log_policy)


def bench_planner(
    *, tasks: int = 1000, repeats: int = 20, imitation_occupancy: str | None = None,
    chunk: int | None = None,
) -> dict:
    """Times soft value iteration + state visitations, single and batched.

    `median_ms_per_task_batched` is `planning.soft_visitations_batched` on `tasks`
    rewards sharing the reference dynamics; `median_ms_per_task_vmap` is the plain
    `jax.vmap` of the one-task functions, for comparison.

    Args:
      tasks: batch size (one shared dynamics, one reward each).
      repeats: timed repetitions (median reported).
      imitation_occupancy: optional .npy of imitation's D [T+1, S] on the reference
        MDP (`imitation_solver.py --save-occupancy`), to report the max difference.
      chunk: the batched planner's chunk (default: its own, by backend).
    """
    mdp, reward_np = imitation_reference_mdp()
    reward = jnp.asarray(reward_np, jnp.float32)
    single = jax.jit(_solve)
    vmapped = jax.jit(jax.vmap(_solve, in_axes=(None, 0)))
    batched = jax.jit(lambda m, r: planning.soft_visitations_batched(m, r, chunk=chunk)[1])
    rewards = jax.random.normal(jax.random.key(0), (tasks, mdp.num_states))
    t_single = median_seconds(lambda: single(mdp, reward), repeats=repeats * 5)
    t_batched = median_seconds(lambda: batched(mdp, rewards), repeats=repeats)
    t_vmap = median_seconds(lambda: vmapped(mdp, rewards), repeats=repeats)
    out = {
        "impl": "jmandril",
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "machine": platform.machine(),
        "states": mdp.num_states,
        "actions": mdp.num_actions,
        "horizon": mdp.horizon,
        "dtype": "float32",
        "tasks_batched": tasks,
        "chunk_batched": planning.batch_chunk(tasks, chunk),
        "median_ms_per_task_single": 1e3 * t_single,
        "median_ms_per_task_batched": 1e3 * t_batched / tasks,
        "median_ms_per_task_vmap": 1e3 * t_vmap / tasks,
        "max_abs_diff_batched_vs_vmap": float(
            jnp.abs(batched(mdp, rewards) - vmapped(mdp, rewards)).max()
        ),
    }
    if imitation_occupancy:
        try:
            ref = np.load(imitation_occupancy, allow_pickle=False)
        except ValueError:  # a text file, a pickle: numpy's message speaks of pickling
            raise ValueError(f"{imitation_occupancy}: not a .npy array (write it with "
                             "imitation_solver.py --save-occupancy).") from None
        ours = np.asarray(single(mdp, reward), np.float64)
        if ref.shape != ours.shape:
            raise ValueError(f"{imitation_occupancy}: shape {ref.shape}, expected {ours.shape}.")
        out["max_abs_diff_vs_imitation"] = float(np.abs(ref - ours).max())
        ours_b = np.asarray(batched(mdp, reward[None]), np.float64)[0]
        out["max_abs_diff_batched_vs_imitation"] = float(np.abs(ref - ours_b).max())
        # Exactness, apart from float32 rounding: both planners again in float64.
        with jax.enable_x64(True):
            mdp64, reward64 = imitation_reference_mdp(jnp.float64)
            reward64 = jnp.asarray(reward64, jnp.float64)
            diff = [np.abs(ref - np.asarray(_solve(mdp64, reward64))).max(),
                    np.abs(ref - np.asarray(planning.soft_visitations_batched(
                        mdp64, reward64[None], chunk=chunk)[1][0])).max()]
        out["max_abs_diff_vs_imitation_float64"] = float(max(diff))
    return out


def print_result(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>32}: {v:.4g}" if isinstance(v, float) else f"{k:>32}: {v}")


def _meta_step_inputs(tasks: int, demos: int, widths: tuple[int, ...]):
    """The SpriteWorld MDP, the Table 2 CNN, its parameters and a `MetaTask` batch
    [tasks] of random RGB 80x80 images and demo states, as in
    shared/peers/torch_mandril_step.py.

    Built by one compiled program: op by op, the set-up compiles dozens of small
    programs, which cost the process more resident memory than the meta-step itself.
    """
    from jmandril import maml, nets
    from jmandril.envs.spriteworld import task as task_lib

    mdp = task_lib.spriteworld_mdp()
    net = nets.RewardCNN(widths)

    @jax.jit
    def build(key):
        k0, k1, k2, k3 = jax.random.split(key, 4)
        params = net.init(k0, jnp.zeros((80, 80, 3)))
        images = jax.random.uniform(k1, (tasks, 80, 80, 3))
        shape = (tasks, demos, mdp.horizon + 1)
        s_tr = jax.random.randint(k2, shape, 0, mdp.num_states)
        s_te = jax.random.randint(k3, shape, 0, mdp.num_states)
        batch = jax.vmap(lambda im, a, b: maml.MetaTask(
            maml.demo_target(mdp, im, a), maml.demo_target(mdp, im, b)))(images, s_tr, s_te)
        return params, batch

    params, batch = build(jax.random.key(0))
    return mdp, net, params, batch


def bench_meta_step(
    *, tasks: int = 16, inner_steps: int = 1, demos: int = 1, repeats: int = 5,
    task_map: str = "unroll", widths=(256, 128, 64, 64), first_order: bool = False,
    chunk: int | None = 4,
) -> dict:
    """Times one full MandRIL meta-gradient with the Table 2 CNN (hidden `widths`; the
    paper's by default) on RGB 80x80 input.

    The same computation as shared/peers/torch_mandril_step.py: random images and
    demo states, beta = 1e-3, the second-order gradient of the mean outer loss.
    """
    from jmandril import maml, parallel

    mdp, net, params, batch = _meta_step_inputs(tasks, demos, tuple(widths))

    def slot_loss(params, key, task, slot):
        return maml.meta_loss(params, mdp, net.apply, task, inner_steps=inner_steps,
                              inner_lr=1e-3, first_order=first_order)

    mesh = parallel.make_mesh(1, tasks)
    value_and_grad = parallel.make_value_and_grad(slot_loss, mesh, batch_size=tasks,
                                                  chunk=chunk or 0, task_map=task_map)
    key = jax.random.key(0)

    def grad(params, batch):
        return value_and_grad(params, key, batch)

    t0 = time.perf_counter()
    jax.block_until_ready(grad(params, batch))
    compile_s = time.perf_counter() - t0
    return {
        "impl": "jmandril", "jax": jax.__version__, "backend": jax.default_backend(),
        "device": str(jax.devices()[0]), "tasks": tasks, "inner_steps": inner_steps,
        "demos": demos, "task_map": task_map, "chunk": chunk, "first_order": first_order,
        "widths": list(widths), "compile_s": compile_s,
        # With a persistent compilation cache that holds the program, compile_s is a load.
        "compile_cache": jax.config.jax_compilation_cache_dir,
        "median_s": median_seconds(lambda: grad(params, batch), repeats=repeats, warmup=0),
    }


def bench_meta_step_devices(
    counts: list[int], *, tasks: int = 16, inner_steps: int = 1, demos: int = 1,
    repeats: int = 5, task_map: str = "unroll", widths=(256, 128, 64, 64), chunk: int = 4,
) -> dict:
    """Times the data-parallel meta-gradient (`parallel.make_value_and_grad`) on each
    device count: the same tasks as `bench_meta_step`, split over the devices.

    On a CPU the "devices" are forced host devices sharing the same cores, so the
    ideal speed-up is 1.0: this measures the overhead of sharding, not a gain.
    """
    from jmandril import maml, parallel

    mdp, net, params0, batch = _meta_step_inputs(tasks, demos, tuple(widths))
    batch = jax.tree_util.tree_map(np.asarray, batch)

    def slot_loss(params, key, task, slot):
        return maml.meta_loss(params, mdp, net.apply, task, inner_steps=inner_steps,
                              inner_lr=1e-3)

    rows = []
    for n in counts:
        mesh = parallel.make_mesh(n, tasks)
        grad = parallel.make_value_and_grad(slot_loss, mesh, batch_size=tasks, chunk=chunk,
                                            task_map=task_map)
        params = parallel.replicate(params0, mesh)
        data = parallel.shard_slots(batch, mesh, tasks)
        key = jax.random.key(0)
        t0 = time.perf_counter()
        jax.block_until_ready(grad(params, key, data))
        compile_s = time.perf_counter() - t0
        median = median_seconds(lambda g=grad, p=params, d=data, k=key: g(p, k, d),
                                repeats=repeats, warmup=0)
        rows.append({"devices": n, "compile_s": compile_s, "median_s": median,
                     "tasks_per_s": tasks / median})
    base = rows[0]["median_s"] * rows[0]["devices"]
    for row in rows:
        row["speedup_vs_first"] = rows[0]["median_s"] / row["median_s"]
        row["scaling_efficiency"] = base / (row["median_s"] * row["devices"])
    return {"impl": "jmandril", "jax": jax.__version__, "backend": jax.default_backend(),
            "device": str(jax.devices()[0]), "tasks": tasks, "inner_steps": inner_steps,
            "demos": demos, "task_map": task_map, "chunk": chunk, "by_devices": rows,
            "compile_cache": jax.config.jax_compilation_cache_dir}


def _random_split(key: jax.Array, shape: tuple[int, ...], demos: int):
    """A `DeviceSplit` of random SpriteWorld-shaped tasks, leading axes `shape`."""
    from jmandril.envs.spriteworld import methods
    from jmandril.envs.spriteworld import task as task_lib

    mdp = task_lib.spriteworld_mdp()
    k = jax.random.split(key, 4)
    S, T = mdp.num_states, mdp.horizon
    return methods.DeviceSplit(
        image=jax.random.randint(k[0], shape + (2, 80, 80, 3), 0, 256).astype(jnp.uint8),
        init=jax.nn.softmax(jax.random.normal(k[1], shape + (2, S))),
        cost=jax.random.uniform(k[2], shape + (2, S), maxval=8.0),
        expert_counts=jnp.full(shape + (2, S), T / S),
        demo_states=jax.random.randint(k[3], shape + (2, demos, T + 1), 0, S, jnp.int32))


def bench_batching(*, config: str = "cpu", methods_: tuple[str, ...] | None = None,
                   tasks: int = 32, repeats: int = 3) -> dict:
    """Times each method's training step and its meta-test adaptation with the config's
    task batching (cfg.task_map, cfg.task_chunk) beside "vmap" over every task, side by
    side in one run, on random SpriteWorld-shaped data (no data set needed).

    Training: one gradient of the method's objective over cfg.batch_size slots.
    Adaptation: `adapt_and_score` on `tasks` tasks, 1 demo, 2 SGD steps, the
    test environment scored before and after each (the gradient methods only).
    """
    from jmandril import config as config_lib
    from jmandril import parallel
    from jmandril.envs.spriteworld import methods

    if tasks < 1 or repeats < 1:
        raise ValueError(f"--tasks and --repeats must be >= 1, got {tasks} and {repeats}.")
    base = config_lib.load(config)
    if base.env != methods.ENV:
        raise ValueError(f"bench batching times SpriteWorld's methods; config {config!r} is "
                         f"for env {base.env!r}.")
    names = methods_ or methods.METHODS
    unknown = [m for m in names if m not in methods.METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; choose from "
                         f"{', '.join(methods.METHODS)}.")
    strata = _random_split(jax.random.key(0), (base.batch_size, 2), 4)
    split = _random_split(jax.random.key(1), (tasks,), 2)
    layouts = {"config": (base.task_map, base.task_chunk), "vmap": ("vmap", 0)}
    rows = []
    for method in names:
        row = {"method": method}
        for label, (task_map, chunk) in layouts.items():
            cfg = dataclasses.replace(base, task_map=task_map, task_chunk=chunk)
            mesh = parallel.make_mesh(1, cfg.batch_size)
            params = parallel.replicate(methods.init_params(method, cfg, jax.random.key(2)),
                                        mesh)
            grad = parallel.make_value_and_grad(
                methods.slot_loss(method, cfg), mesh, batch_size=cfg.batch_size,
                chunk=cfg.task_chunk, task_map=cfg.task_map)
            step = functools.partial(grad, params, jax.random.key(3), strata)
            row[f"train_step_s_{label}"] = median_seconds(step, repeats=repeats)  # warm: compile
            if not methods.is_conditional(method):
                adapt = functools.partial(
                    methods.adapt_and_score, method, cfg, parallel.to_host(params), split,
                    num_demos=1, steps=2, lr=1e-3, test_only=True)
                row[f"adapt_s_{label}"] = median_seconds(adapt, repeats=repeats)
        row["train_speedup"] = row["train_step_s_vmap"] / row["train_step_s_config"]
        if "adapt_s_vmap" in row:
            row["adapt_speedup"] = row["adapt_s_vmap"] / row["adapt_s_config"]
        rows.append(row)
    return {"impl": "jmandril", "jax": jax.__version__, "backend": jax.default_backend(),
            "device": str(jax.devices()[0]), "config": config, "task_map": base.task_map,
            "task_chunk": base.task_chunk, "batch_size": base.batch_size,
            "adapt_tasks": tasks, "by_method": rows}


def xla_flops(fn: Callable, *args) -> float:
    """The floating-point operations XLA's cost analysis counts in `jit(fn)(*args)`
    (NaN where the backend reports none)."""
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per computation
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan")))


def bench_floor(*, config: str = "cpu", size: int = 2048, repeats: int = 5) -> dict:
    """The machine's float32 peak beside the work of one task's training, adaptation
    and scoring steps in the config's nets, each as a fraction of that peak.

    Peak: a [size, size] @ [size, size] matmul and a 3x3, 64-to-64-channel convolution
    over 8 images of 80 x 80 (FLOPs by hand: 2 per multiply-add). Pieces, for one task,
    their FLOPs from XLA's cost analysis and their median time, each jitted alone:
    `train` MandRIL's second-order meta-gradient (cfg.inner_steps inner steps), `adapt`
    one SGD step of meta-test adaptation (the MaxEnt gradient and the update), `score`
    one scoring of the hard and soft policies' EVD in both environments.
    """
    from jmandril import config as config_lib
    from jmandril import maml
    from jmandril.envs.spriteworld import methods
    from jmandril.envs.spriteworld import task as task_lib

    if size < 64 or repeats < 1:
        raise ValueError(f"--size must be >= 64 and --repeats >= 1, got {size} and {repeats}.")
    cfg = config_lib.load(config)
    if cfg.env != methods.ENV:
        raise ValueError(f"bench floor times SpriteWorld's pieces; config {config!r} is for "
                         f"env {cfg.env!r}.")
    k = jax.random.split(jax.random.key(0), 4)
    a = jax.random.normal(k[0], (size, size), jnp.float32)
    b = jax.random.normal(k[1], (size, size), jnp.float32)
    x = jax.random.normal(k[2], (8, 80, 80, 64), jnp.float32)
    w = jax.random.normal(k[3], (3, 3, 64, 64), jnp.float32)
    matmul = jax.jit(lambda a, b: a @ b)
    conv = jax.jit(lambda x, w: jax.lax.conv_general_dilated(
        x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")))
    peaks = {
        "matmul": 2.0 * size ** 3 / median_seconds(lambda: matmul(a, b), repeats=repeats),
        "conv": 2.0 * 8 * 80 * 80 * 64 * 64 * 9 / median_seconds(lambda: conv(x, w),
                                                                repeats=repeats)}
    mdp = task_lib.spriteworld_mdp()
    fn = methods.reward_fn("mandril", cfg)
    params = methods.init_params("mandril", cfg, jax.random.key(1))
    data = _random_split(jax.random.key(2), (1,), 4)
    image = data.image[0, 0]
    target = maml.demo_target(mdp, image, data.demo_states[0, 0, :1])
    task = maml.MetaTask(train=target, test=maml.IRLTarget(
        data.image[0, 1], data.init[0, 1], data.expert_counts[0, 1]))
    tx = maml.inner_sgd(cfg.inner_lr)

    def train_piece(p, task):
        return jax.grad(maml.meta_loss)(p, mdp, fn, task, inner_steps=cfg.inner_steps,
                                        inner_lr=cfg.inner_lr)

    def adapt_piece(p, target):
        g = jax.grad(maml.irl_loss)(p, mdp, fn, target)
        updates, _ = tx.update(g, tx.init(p), p)
        return jax.tree_util.tree_map(lambda a, u: a + u, p, updates)

    def score_piece(p, data):
        return methods._score(fn, p, data, 0, lambda e: data.image[0, e])

    pieces = {"train": (train_piece, (params, task)), "adapt": (adapt_piece, (params, target)),
              "score": (score_piece, (params, data))}
    out = {"impl": "jmandril", "jax": jax.__version__, "backend": jax.default_backend(),
           "device": str(jax.devices()[0]), "config": config,
           "widths": list(cfg.spriteworld.widths), "inner_steps": cfg.inner_steps,
           "peak_matmul_gflops": peaks["matmul"] / 1e9, "peak_conv_gflops": peaks["conv"] / 1e9}
    for name, (piece, args) in pieces.items():
        flops = xla_flops(piece, *args)
        jitted = jax.jit(piece)
        seconds = median_seconds(lambda jitted=jitted, args=args: jitted(*args),
                                 repeats=repeats)
        out[f"{name}_gflop"] = flops / 1e9
        out[f"{name}_s"] = seconds
        out[f"{name}_gflops"] = flops / seconds / 1e9
        out[f"{name}_of_conv_peak"] = flops / seconds / peaks["conv"]
    # The config's whole training step (cfg.batch_size slots, its task batching), against
    # the per-task FLOPs above times the slots.
    from jmandril import parallel

    mesh = parallel.make_mesh(1, cfg.batch_size)
    strata = _random_split(jax.random.key(3), (cfg.batch_size, 2), 4)
    grad = parallel.make_value_and_grad(methods.slot_loss("mandril", cfg), mesh,
                                        batch_size=cfg.batch_size, chunk=cfg.task_chunk,
                                        task_map=cfg.task_map)
    replicated = parallel.replicate(params, mesh)
    step_s = median_seconds(lambda: grad(replicated, jax.random.key(4), strata),
                            repeats=repeats)
    out["train_step_s"] = step_s
    out["train_step_gflops"] = out["train_gflop"] * cfg.batch_size / step_s
    out["train_step_of_matmul_peak"] = out["train_step_gflops"] * 1e9 / peaks["matmul"]
    return out


def _peak_rss_gb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def bench_houses(*, size: int = 12, tasks: int = 4, inner_steps: int = 3, repeats: int = 3,
                 dense: bool = True, seed: int = 0) -> dict:
    """Times the Table 3 reward net over every state of one house, and one MandRIL
    meta-step (second order, `inner_steps` SGD steps, `tasks` environments in the same
    house, outer loss on the expert's visitations).

    Beside the net it times the dense reference (one-hot 61-channel convolutions over
    every free cell's views) in the same process, so the ratio is side by side. Peak
    memory is the process's peak RSS after each phase (it only grows).
    """
    from jax import lax

    from jmandril import config, maml, nets
    from jmandril.envs.houses import layout, patches, render
    from jmandril.envs.houses import methods as methods_houses
    from jmandril.envs.houses import task as task_lib

    rng = np.random.default_rng(seed)
    house = layout.generate_house(rng, size)
    pano = render.panoramas(render.render_views(house))
    t0 = time.perf_counter()
    code = patches.encode_house(pano, house.free, task_lib.NUM_HELD, int(house.free.sum()))
    encode_s = time.perf_counter() - t0
    code = jax.tree_util.tree_map(jnp.asarray, code)
    net = nets.PanoramaNet(task_lib.NUM_HELD)
    params = net.init(jax.random.key(0), code)
    table = task_lib.next_state_table(house)
    out = {"impl": "jmandril", "jax": jax.__version__, "backend": jax.default_backend(),
           "device": str(jax.devices()[0]), "house_size": size, "states": int(table.shape[0]),
           "free_cells": int(house.free.sum()), "pixels": int(code.pixel.size),
           "patches7": int(code.sub.shape[0]), "patches5": int(code.classes5.shape[0]),
           "encode_s": encode_s, "rss_gb_start": _peak_rss_gb()}
    forward = jax.jit(net.apply)
    gradient = jax.jit(jax.grad(lambda p: jnp.sum(jnp.tanh(net.apply(p, code)))))
    jax.block_until_ready(forward(params, code))
    jax.block_until_ready(gradient(params))
    out["net_forward_ms"] = 1e3 * median_seconds(lambda: forward(params, code), repeats=repeats)
    out["net_grad_ms"] = 1e3 * median_seconds(lambda: gradient(params), repeats=repeats)
    if dense:
        cells = np.flatnonzero(house.free.ravel())
        views = jnp.asarray(pano[cells * 4].reshape(-1, render.ROWS, render.COLS))
        trunk = params["params"]["PanoramaTrunk_0"]
        dn = ("NHWC", "HWIO", "NHWC")

        def dense_trunk(p):
            x = jax.nn.one_hot(views, 61)
            x = jax.nn.relu(lax.conv_general_dilated(
                x, p["conv1_kernel"], (1, 1), ((2, 2), (2, 2)), dimension_numbers=dn)
                + p["conv1_bias"])
            return jax.nn.relu(lax.conv_general_dilated(
                x, p["conv2_kernel"], (1, 1), ((1, 1), (1, 1)), dimension_numbers=dn)
                + p["conv2_bias"])

        dense_fwd = jax.jit(dense_trunk)
        dense_grad = jax.jit(jax.grad(lambda p: jnp.sum(jnp.tanh(dense_trunk(p)))))
        patch_grad = jax.jit(jax.grad(lambda p: jnp.sum(jnp.tanh(nets.PanoramaTrunk().apply(
            {"params": p}, code.pixel, code.sub, code.classes5)))))
        patch_fwd = jax.jit(lambda p: nets.PanoramaTrunk().apply(
            {"params": p}, code.pixel, code.sub, code.classes5))
        for f in (dense_fwd, dense_grad, patch_fwd, patch_grad):
            jax.block_until_ready(f(trunk))
        out["trunk_forward_ms_dense"] = 1e3 * median_seconds(lambda: dense_fwd(trunk),
                                                              repeats=repeats)
        out["trunk_forward_ms_patches"] = 1e3 * median_seconds(lambda: patch_fwd(trunk),
                                                                repeats=repeats)
        out["trunk_grad_ms_dense"] = 1e3 * median_seconds(lambda: dense_grad(trunk),
                                                           repeats=repeats)
        out["trunk_grad_ms_patches"] = 1e3 * median_seconds(lambda: patch_grad(trunk),
                                                             repeats=repeats)
        out["trunk_grad_speedup"] = out["trunk_grad_ms_dense"] / out["trunk_grad_ms_patches"]
    out["rss_gb_after_net"] = _peak_rss_gb()

    # A meta-batch of `tasks` environments of this house (expert demos, random starts).
    tasks_ = []
    for i in range(tasks):
        env = task_lib.draw_environment(rng, house)
        mdp = task_lib.house_mdp(house, env.init)
        states, _ = task_lib.sample_demos(jax.random.key(i), mdp, env.log_policy, 5)
        _, counts = methods_houses.expert(mdp.next_state, mdp.init,
                                           jnp.asarray(env.success, jnp.float32))
        tasks_.append((mdp, maml.MetaTask(maml.demo_target(mdp, code, states),
                                          maml.IRLTarget(code, mdp.init, counts))))

    inner_lr = config.load("houses_cpu").inner_lr  # the rate does not change the cost

    def meta_loss(p):
        return sum(maml.meta_loss(p, mdp, methods_houses.reward_fn, task,
                                  inner_steps=inner_steps, inner_lr=inner_lr)
                   for mdp, task in tasks_) / tasks

    step = jax.jit(jax.value_and_grad(meta_loss))
    t0 = time.perf_counter()
    jax.block_until_ready(step(params))
    out["meta_step_compile_s"] = time.perf_counter() - t0
    out["meta_step_tasks"], out["inner_steps"] = tasks, inner_steps
    out["meta_step_s"] = median_seconds(lambda: step(params), repeats=repeats, warmup=0)
    out["rss_gb_after_meta_step"] = _peak_rss_gb()
    return out
