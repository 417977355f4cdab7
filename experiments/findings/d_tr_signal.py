"""How much of the expert's inner gradient a few sampled demos carry (SpriteWorld).

MandRIL's inner step moves the reward along the MaxEnt gradient E[mu | start] - mu_D.
With D_tr = the exact expert visitations (start: the whole start distribution) that
gradient has no sampling noise; with n sampled demos (start: their own start states) it
is an estimate of it. At the zero reward (the planner's uniform policy, where a prior's
adaptation starts from a flat reward) this prints, over meta-train tasks, the cosine
between the n-demo gradient and the expert's and the ratio of their norms:

  .venv/bin/python experiments/findings/d_tr_signal.py [--data DIR] [--tasks 200]
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from jmandril import maml, planning
from jmandril.envs.spriteworld import dataset, task


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/spriteworld")
    p.add_argument("--tasks", type=int, default=200)
    args = p.parse_args()
    split = dataset.load_split(args.data, "meta_train", rows=np.arange(args.tasks))
    mdp = task.spriteworld_mdp()
    counts = jnp.asarray(split.expert_visitations[:, 0, :-1].sum(1))  # [N, S]
    init = jnp.asarray(split.init[:, 0])
    demos = jnp.asarray(split.demo_states[:, 0].astype(np.int32))  # [N, K, T+1]

    def expected(start):  # E[mu | s_0 ~ start] under the zero reward
        m = mdp.replace(init=start)
        return planning.visitation_counts(m, planning.soft_value_iteration(
            m, jnp.zeros(mdp.num_states))[1])

    @jax.jit
    def grads(i, n):
        g_exp = expected(init[i]) - counts[i]
        mask = (jnp.arange(demos.shape[1]) < n) / n
        target = maml.demo_target(mdp, None, demos[i], mask.astype(jnp.float32))
        g_dem = expected(target.start) - target.counts
        cos = g_exp @ g_dem / (jnp.linalg.norm(g_exp) * jnp.linalg.norm(g_dem))
        return cos, jnp.linalg.norm(g_dem) / jnp.linalg.norm(g_exp)

    half = demos.shape[1] // 2
    print(f"{args.tasks} meta-train tasks, zero reward; mean (10th-90th percentile)")
    print(f"{'demos':>6} {'cosine with the expert gradient':>34} {'norm ratio':>22}")
    for n in (1, 2, 3, 5, 10, 20):
        if n > half:
            break
        cos, ratio = (np.asarray(x) for x in jax.vmap(lambda i, n=n: grads(i, n))(
            jnp.arange(args.tasks)))
        lo, hi = np.percentile(cos, [10, 90])
        rlo, rhi = np.percentile(ratio, [10, 90])
        print(f"{n:>6} {cos.mean():>14.3f} ({lo:.3f}-{hi:.3f}){'':>6} {ratio.mean():>8.2f} "
              f"({rlo:.2f}-{rhi:.2f})")


if __name__ == "__main__":
    main()
