"""The matmul shapes XLA:CPU runs slowly, behind `nets.gathered_linear`.

    .venv/bin/python experiments/bench/xla_cpu_shapes.py

A kernel gradient contracts the rows of a layer (views, pixels) into a large output,
[rows, d]^T @ [rows, k] with few rows. Times (ms, median of 10, float32) each product
three ways: with the rows-major operand as it comes (what autodiff emits), with that
operand laid out contraction-last first (the same product), and in 8 batched blocks
of d (what `gathered_linear` does). The shapes are the Houses net's first MLP layer
(280 views, 24,576 features, 128 units) and the paper CNN's conv2 after space-to-depth
(400 pixels, 4096 = 2 x 2 x 1024 inputs, 128 outputs).

Then the float32 matmul precision setting (`jax.default_matmul_precision`): whether a
matmul and a 5 x 5 convolution (3 -> 256 channels) give bit-identical outputs under each
setting (where they do, the backend ignores it) and their times.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jmandril.bench import median_seconds

SHAPES = {"Houses MLP(32) kernel gradient": (280, 24576, 128),
          "paper CNN conv2 kernel gradient": (400, 4096, 128)}


def _ms(fn, *args) -> float:
    jax.block_until_ready(fn(*args))
    return 1e3 * median_seconds(lambda: fn(*args), repeats=10)


def main() -> None:
    as_emitted = jax.jit(lambda a, g: a.T @ g)  # a [rows, d]: contraction on the major axis
    laid_out = jax.jit(lambda at, g: at @ g)  # at [d, rows]: the same product
    blocked = jax.jit(lambda a, g: jnp.einsum(
        "bvd,vk->bdk", a.reshape(a.shape[0], 8, -1).transpose(1, 0, 2), g).reshape(-1, g.shape[1]))
    print(f"{'case':>32} | {'as emitted':>10} | {'laid out':>9} | {'8 blocks':>9} | max diff")
    for name, (rows, d, k) in SHAPES.items():
        ka, kg = jax.random.split(jax.random.key(0))
        a = jax.random.normal(ka, (rows, d))
        g = jax.random.normal(kg, (rows, k))
        at = jnp.asarray(a.T)
        ref = as_emitted(a, g)
        diff = max(float(jnp.abs(f(x, g) - ref).max()) for f, x in ((laid_out, at), (blocked, a)))
        print(f"{name:>32} | {_ms(as_emitted, a, g):8.1f} ms | {_ms(laid_out, at, g):6.1f} ms"
              f" | {_ms(blocked, a, g):6.1f} ms | {diff:.1e}")
    _precisions()


def _precisions() -> None:
    ka, kb, kx, kw = jax.random.split(jax.random.key(1), 4)
    a, b = jax.random.normal(ka, (1024, 1024)), jax.random.normal(kb, (1024, 1024))
    x, w = jax.random.normal(kx, (16, 3, 80, 80)), jax.random.normal(kw, (256, 3, 5, 5))
    ops = {"1024-cube matmul": (lambda a, b: a @ b, a, b),
           "conv 5x5, 3->256, 16 x 80 x 80": (
               lambda x, w: jax.lax.conv(x, w, (1, 1), "SAME"), x, w)}
    print(f"\n{jax.default_backend()} backend, matmul precision | " + " | ".join(ops))
    ref = {}
    for precision in ("highest", "default", "bfloat16"):
        cells = []
        with jax.default_matmul_precision(precision):
            for name, (fn, u, v) in ops.items():
                fn = jax.jit(fn)  # traced under the setting
                out = fn(u, v)
                if name not in ref:
                    ref[name], same = out, "the reference"
                elif bool((out == ref[name]).all()):
                    same = "bit-identical"
                else:
                    same = f"max diff {float(jnp.abs(out - ref[name]).max()):.1e}"
                cells.append(f"{_ms(fn, u, v):6.1f} ms, {same}")
        print(f"{precision:>32} | " + " | ".join(cells))


if __name__ == "__main__":
    main()
