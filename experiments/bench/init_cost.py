"""What a first `RewardCNN.init` costs, and why: prints the jitted init's trace, compile
and run times, the CNN's first forward call, and the compile of five Glorot-sized
threefry draws alone. Run in a fresh process with the compile cache off:

    JMANDRIL_COMPILE_CACHE=0 .venv/bin/python experiments/bench/init_cost.py
"""

import time

import jax
import jax.numpy as jnp

from jmandril import nets


def main() -> None:
    net = nets.RewardCNN(widths=(16, 16, 8, 8))  # the README's library example
    image = jnp.zeros((80, 80, 3))
    key = jax.random.key(2)
    t0 = time.perf_counter()
    lowered = jax.jit(net.init).lower(key, image)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    params = jax.block_until_ready(compiled(key, image))
    t3 = time.perf_counter()
    jax.block_until_ready(jax.jit(net.apply)(params, image))
    t4 = time.perf_counter()
    draws = jax.jit(lambda k: [jax.random.normal(jax.random.fold_in(k, i), (8, 8, 16, 16))
                               for i in range(5)])
    jax.block_until_ready(draws(key))
    t5 = time.perf_counter()
    print(f"init: trace and lower {t1 - t0:.2f} s, compile {t2 - t1:.2f} s, run "
          f"{t3 - t2:.3f} s; the CNN's first call {t4 - t3:.2f} s; five threefry draws, "
          f"compiled and run {t5 - t4:.2f} s")


if __name__ == "__main__":
    main()
