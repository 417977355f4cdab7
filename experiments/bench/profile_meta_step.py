"""Where a SpriteWorld meta-step's time goes, on a config's CNN (`cpu` by default).

    .venv/bin/python experiments/bench/profile_meta_step.py [--config paper]

Times, per task (4 tasks unrolled in one jitted gradient, as training runs them):
  * the whole second-order MandRIL meta-gradient (1 inner step, exact visitations);
  * the CNN part alone: the same computation with the planner replaced by a quadratic
    stand-in loss (same shapes, no value iteration);
  * the planner part alone: the real MaxEnt loss with a tiny linear reward net;
and then each convolution layer's forward pass beside the same work as one matmul
(im2col), its input- and kernel-gradients as `nets.strided_conv2d` runs them, and plain
matmuls at growing sizes: what fraction of the machine's matmul rate the convolutions
reach. Last, the host loop's own cost in a 16-task training step (4 compiled calls of 4
tasks, as `parallel.make_value_and_grad` runs them, each adding its gradient to the
sum): the same loop with a slot loss that does no work, on the CNN's parameters.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
from jax import lax

from jmandril import config, maml, nets, parallel
from jmandril.bench import median_seconds
from jmandril.envs.spriteworld import methods
from jmandril.envs.spriteworld import task as task_lib

B = 4  # tasks per compiled call, as the cpu config's task_chunk
DN = ("NHWC", "HWIO", "NHWC")


def meta_gradients(cfg) -> None:
    mdp = task_lib.spriteworld_mdp()
    S = mdp.num_states
    key = jax.random.key(0)
    images = jax.random.uniform(key, (B, 2, 80, 80, 3))
    counts = jax.random.dirichlet(key, jnp.ones(S), (B, 2)) * task_lib.HORIZON
    starts = jax.random.dirichlet(jax.random.key(1), jnp.ones(S), (B, 2))
    fn = methods.reward_fn("mandril", cfg)
    params = methods.init_params("mandril", cfg, key)

    def target(i, e):
        return maml.IRLTarget(images[i, e], starts[i, e], counts[i, e])

    def total(params, fn, planner: bool):
        out = 0.0
        for i in range(B):
            task = maml.MetaTask(target(i, 0), target(i, 1))
            if planner:
                out += maml.meta_loss(params, mdp, fn, task, inner_steps=1, inner_lr=1e-3)
            else:
                def loss(p, t):
                    r = fn(p, t.inputs)
                    return jnp.sum(r * t.counts) + 0.5 * jnp.sum(r**2 * t.start)
                g = jax.grad(loss)(params, task.train)
                phi = jax.tree_util.tree_map(lambda a, b: a - 1e-3 * b, params, g)
                out += loss(phi, task.test)
        return out

    def tiny(p, image):  # 4x4 average pooling to the grid, then a linear map: no CNN
        return (image.reshape(20, 4, 20, 4, 3).mean((1, 3)).reshape(S, 3) @ p["w"])[:, 0]

    cases = {"whole meta-gradient": (params, fn, True),
             "CNN part (planner replaced)": (params, fn, False),
             "planner part (tiny net)": ({"w": jnp.full((3, 1), 0.1)}, tiny, True)}
    for name, (p, f, planner) in cases.items():
        grad = jax.jit(jax.grad(lambda p, f=f, planner=planner: total(p, f, planner)))
        jax.block_until_ready(grad(p))
        ms = 1e3 * median_seconds(lambda p=p, grad=grad: grad(p), repeats=7) / B
        print(f"{name:30s} {ms:7.1f} ms per task")
    forward = jax.jit(lambda p: sum(fn(p, images[i, 0]).sum() for i in range(B)))
    jax.block_until_ready(forward(params))
    ms = 1e3 * median_seconds(lambda: forward(params), repeats=7) / B
    print(f"{'CNN forward alone':30s} {ms:7.2f} ms per image")


def layers(cfg) -> None:
    key = jax.random.key(0)
    w1, w2, w3, w4 = cfg.spriteworld.widths
    shapes = [((1, 80, 80, 3), (8, 8, 3, w1), 2, 3), ((1, 40, 40, w1), (4, 4, w1, w2), 2, 1),
              ((1, 20, 20, w2), (3, 3, w2, w3), 1, 1), ((1, 20, 20, w3), (3, 3, w3, w4), 1, 1)]
    for xs, ws, stride, pad in shapes:
        x, w = jax.random.normal(key, xs), jax.random.normal(key, ws)
        conv = jax.jit(lambda x, w, s=stride, p=pad: lax.conv_general_dilated(
            x, w, (s, s), ((p, p), (p, p)), dimension_numbers=DN))
        y = conv(x, w)
        flops = 2 * y.size * ws[0] * ws[1] * ws[2]
        t = median_seconds(lambda x=x, w=w, conv=conv: conv(x, w), repeats=21)
        patches = lax.conv_general_dilated_patches(x, ws[:2], (stride, stride),
                                                   ((pad, pad), (pad, pad)),
                                                   dimension_numbers=DN)
        a = patches.reshape(-1, patches.shape[-1])
        b = jax.random.normal(key, (a.shape[1], ws[3]))
        mm = jax.jit(jnp.matmul)
        mm(a, b)
        tm = median_seconds(lambda a=a, b=b, mm=mm: mm(a, b), repeats=21)
        ours = jax.jit(lambda x, w, s=stride, p=pad, y=y: jax.vjp(
            lambda x, w: nets.strided_conv2d(x, w, s, p), x, w)[1](y))
        ours(x, w)
        tb = median_seconds(lambda x=x, w=w, ours=ours: ours(x, w), repeats=21)
        print(f"conv {str(ws):18s} {t * 1e3:6.3f} ms, {flops / t / 1e9:5.1f} GFLOP/s | "
              f"as one matmul {a.shape[0]}x{a.shape[1]}x{ws[3]}: {flops / tm / 1e9:5.1f} GFLOP/s"
              f" | both gradients {tb * 1e3:6.3f} ms, {2 * flops / tb / 1e9:5.1f} GFLOP/s")
    for m, k, n in [(1600, 192, 64), (12800, 192, 64), (400, 1024, 64), (3200, 1024, 64),
                    (2048, 2048, 2048)]:
        a, b = jax.random.normal(key, (m, k)), jax.random.normal(key, (k, n))
        mm = jax.jit(jnp.matmul)
        mm(a, b)
        t = median_seconds(lambda a=a, b=b, mm=mm: mm(a, b), repeats=11)
        print(f"matmul {m}x{k}x{n}: {2 * m * k * n / t / 1e9:6.1f} GFLOP/s")


def host_loop(cfg, batch: int = 16) -> None:
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    mesh = parallel.make_mesh(1, batch)
    # The slot's loss reads the parameters (so the gradient is a full-size tree) and
    # nothing else: what is left is dispatch, slicing and summing.
    def idle(p, key, data, slot):
        return 0.0 * sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(p)) + data.sum()
    vg = parallel.make_value_and_grad(idle, mesh, batch_size=batch, chunk=B,
                                      task_map="unroll")
    data = jnp.zeros((batch, 1))
    key = jax.random.key(0)
    jax.block_until_ready(vg(params, key, data))
    ms = 1e3 * median_seconds(lambda: vg(params, key, data), repeats=21)
    print(f"host loop of a {batch}-task step ({batch // B} calls), no work: {ms:6.2f} ms")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="cpu", help="a SpriteWorld config (cpu, paper)")
    name = parser.parse_args().config
    try:
        cfg = config.load(name)
    except config.ConfigError as err:
        raise SystemExit(f"profile_meta_step: error: {err}") from None
    if cfg.env != "spriteworld":
        raise SystemExit(f"profile_meta_step: error: {name} is a {cfg.env} config; give a "
                         "SpriteWorld one (cpu, paper).")
    print(f"backend {jax.default_backend()}, {jax.devices()[0].device_kind}, "
          f"widths {list(cfg.spriteworld.widths)}")
    meta_gradients(cfg)
    layers(cfg)
    host_loop(cfg)
