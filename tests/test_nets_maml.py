import json

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from jmandril import maml, nets, planning
from jmandril.mdp import grid_mdp


@pytest.mark.parametrize("form", [nets.conv2d, nets.strided_conv2d])
@pytest.mark.parametrize("stride, pad, k", [(2, 3, 8), (2, 1, 4), (1, 1, 3), (1, 0, 1)])
def test_conv2d_matches_lax_conv_to_second_order(stride, pad, k, form):
    # strided_conv2d runs the stride-2 cases as stride-1 convs on a space-to-depth image.
    kx, kw, kv = jax.random.split(jax.random.key(0), 3)
    x = jax.random.normal(kx, (1, 12, 12, 3))
    w = 0.3 * jax.random.normal(kw, (k, k, 3, 4))

    def ref(x, w):
        return jax.lax.conv_general_dilated(x, w, (stride, stride), ((pad, pad), (pad, pad)),
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))

    def loss(conv):
        # A nonlinear scalar, so that second derivatives in x and w are not trivial.
        return lambda x, w: jnp.sum(jnp.tanh(conv(x, w)) ** 2)

    ours = loss(lambda x, w: form(x, w, stride, pad))
    theirs = loss(ref)
    np.testing.assert_allclose(ours(x, w), theirs(x, w), rtol=1e-5)
    for a, b in zip(jax.grad(ours, (0, 1))(x, w), jax.grad(theirs, (0, 1))(x, w), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    v = jax.random.normal(kv, w.shape)

    def hvp(f):  # second order: d/dw of <grad_w f, v>, and d/dx of the same
        return jax.grad(lambda x, w: jnp.vdot(jax.grad(f, 1)(x, w), v), (0, 1))(x, w)

    for a, b in zip(hvp(ours), hvp(theirs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("pixels", [16, 6])  # in 8 blocks of pixels, and in one
def test_gathered_linear_matches_the_expression_to_second_order(pixels):
    kt, ki, kk, kv = jax.random.split(jax.random.key(0), 4)
    table = jax.random.normal(kt, (9, 3))
    index = jax.random.randint(ki, (5, pixels), 0, 9)
    kernel = 0.3 * jax.random.normal(kk, (pixels * 3, 4))

    def loss(linear):
        return lambda t, k: jnp.sum(jnp.tanh(linear(t, k)) ** 2)

    ours = loss(lambda t, k: nets.gathered_linear(t, index, k))
    theirs = loss(lambda t, k: t[index].reshape(index.shape[0], -1) @ k)
    np.testing.assert_allclose(ours(table, kernel), theirs(table, kernel), rtol=1e-6)
    for a, b in zip(jax.grad(ours, (0, 1))(table, kernel), jax.grad(theirs, (0, 1))(table, kernel),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for arg, v in enumerate((jax.random.normal(kv, table.shape),
                             jax.random.normal(kv, kernel.shape))):
        def hvp(f, arg=arg, v=v):  # every second derivative, through each backward map
            return jax.grad(lambda t, k: jnp.vdot(jax.grad(f, arg)(t, k), v), (0, 1))(
                table, kernel)

        for a, b in zip(hvp(ours), hvp(theirs), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # Under vmap (a GPU's task layout), per task as in a loop.
    tables = jnp.stack([table, 2.0 * table])
    batched = jax.vmap(jax.grad(ours, (0, 1)), in_axes=(0, None))(tables, kernel)
    for t in range(2):
        for a, b in zip(batched, jax.grad(theirs, (0, 1))(tables[t], kernel), strict=True):
            np.testing.assert_allclose(a[t], b, rtol=1e-5, atol=1e-6)
    with pytest.raises(AssertionError):  # a kernel that does not fit the gathered rows
        nets.gathered_linear(table, index, kernel[1:])
    with pytest.raises(AssertionError):  # float indices
        nets.gathered_linear(table, index.astype(jnp.float32), kernel)
    indices = jnp.stack([index, index[::-1]])  # each task its own house

    def per_task(linear):
        return lambda t, i, k: jnp.sum(jnp.tanh(linear(t, i, k)) ** 2)

    got = jax.vmap(jax.grad(per_task(nets.gathered_linear), (0, 2)))(tables, indices,
                                                                      jnp.stack([kernel] * 2))
    plain = per_task(lambda t, i, k: t[i].reshape(i.shape[0], -1) @ k)
    for t in range(2):
        want = jax.grad(plain, (0, 2))(tables[t], indices[t], kernel)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a[t], b, rtol=1e-5, atol=1e-6)


def test_reward_cnn_maps_an_image_to_400_rewards_and_matches_flax_conv():
    net = nets.RewardCNN((8, 8, 4, 4))
    image = jax.random.uniform(jax.random.key(0), (80, 80, 3))
    params = net.init(jax.random.key(1), image)
    reward = net.apply(params, image)
    chex.assert_shape(reward, (400,))

    class Reference(nn.Module):  # the same architecture with flax's own Conv
        @nn.compact
        def __call__(self, x):
            x = x[None]
            x = nn.relu(nn.Conv(8, (8, 8), (2, 2), padding=3)(x))
            x = nn.relu(nn.Conv(8, (4, 4), (2, 2), padding=1)(x))
            x = nn.relu(nn.Conv(4, (3, 3), padding=1)(x))
            x = nn.relu(nn.Conv(4, (3, 3), padding=1)(x))
            return nn.Conv(1, (1, 1), use_bias=False)(x).reshape(-1)

    renamed = {"params": {k: v for k, v in params["params"].items()}}
    np.testing.assert_allclose(Reference().apply(renamed, image), reward, rtol=1e-5, atol=1e-6)
    with pytest.raises(AssertionError):
        net.apply(params, image[None])


def test_conditional_nets_read_the_demos_with_their_environment():
    image = jax.random.uniform(jax.random.key(3), (80, 80, 3))
    demo_image = jax.random.uniform(jax.random.key(4), (80, 80, 3))
    demos = jnp.array([[0, 21, 42, 63] + [63] * 12, [399] * 16])
    vis = nets.visitation_channel(demos)
    chex.assert_shape(vis, (80, 80, 1))
    assert float(vis[0:4, 0:4].mean()) > float(vis[40:44, 40:44].mean())
    # A zero weight masks a demo out: one shape serves every demo count.
    np.testing.assert_allclose(nets.visitation_channel(demos, jnp.array([1.0, 0.0])),
                               nets.visitation_channel(demos[:1]), atol=1e-7)
    for net in (nets.DemoConditionalCNN((4, 4, 4, 4), embedding=4),
                nets.LSTMConditionalCNN((4, 4, 4, 4), hidden=8, embedding=4)):
        params = net.init(jax.random.key(0), image, demo_image, demos)
        # FiLM starts at zero (the plain CNN): perturb it so that the demos can matter.
        params = jax.tree_util.tree_map_with_path(
            lambda path, p: p + 0.5 if "Dense" in jax.tree_util.keystr(path) else p, params)
        out = net.apply(params, image, demo_image, demos)
        chex.assert_shape(out, (400,))
        assert not np.allclose(out, net.apply(params, image, demo_image, demos[:1]))
        assert not np.allclose(out, net.apply(params, image, image, demos))  # its image too
        np.testing.assert_allclose(
            net.apply(params, image, demo_image, demos, jnp.array([1.0, 0.0])),
            net.apply(params, image, demo_image, demos[:1]), rtol=1e-5, atol=1e-6)


def test_the_appendix_conditional_nets_read_a_map_channel_and_not_the_demos_image():
    image = jax.random.uniform(jax.random.key(3), (80, 80, 3))
    demo_image = jax.random.uniform(jax.random.key(4), (80, 80, 3))
    demos = jnp.array([[0, 21, 42, 63] + [63] * 12, [399] * 16])
    for net in (nets.DemoMapCNN((4, 4, 4, 4)),
                nets.LSTMMapCNN((4, 4, 4, 4), hidden=8, embedding=4)):
        params = net.init(jax.random.key(0), image, demo_image, demos)
        # The first convolution reads 4 channels: the image and the map.
        kernels = [p for path, p in jax.tree_util.tree_leaves_with_path(params)
                   if "kernel" in jax.tree_util.keystr(path) and p.ndim == 4]
        assert kernels[0].shape[2] == 4
        out = net.apply(params, image, demo_image, demos)
        chex.assert_shape(out, (400,))
        assert not np.allclose(out, net.apply(params, image, demo_image, demos[:1]))
        # The demos' own environment is not an input of the appendix's forms.
        np.testing.assert_array_equal(out, net.apply(params, image, image, demos))
        np.testing.assert_allclose(
            net.apply(params, image, demo_image, demos, jnp.array([1.0, 0.0])),
            net.apply(params, image, demo_image, demos[:1]), rtol=1e-5, atol=1e-6)
    # DemoMapCNN's channel is the visitation map itself: a reward CNN on the image and
    # the map, with the same parameters, gives the same rewards.
    net = nets.DemoMapCNN((4, 4, 4, 4))
    params = net.init(jax.random.key(0), image, demo_image, demos)
    x = jnp.concatenate([image, nets.visitation_channel(demos)], -1)
    np.testing.assert_allclose(net.apply(params, image, demo_image, demos),
                               nets.RewardCNN((4, 4, 4, 4)).apply(
                                   {"params": params["params"]["RewardCNN_0"]}, x), rtol=1e-6)


def test_weighted_demo_target_is_the_target_of_the_kept_demos():
    mdp = grid_mdp(3, 3, moves=8, horizon=4)
    states = jnp.array([[0, 1, 2, 5, 8], [4, 4, 4, 4, 4], [6, 7, 8, 8, 8]])
    weighted = maml.demo_target(mdp, None, states, jnp.array([0.5, 0.0, 0.5]))
    kept = maml.demo_target(mdp, None, states[jnp.array([0, 2])])
    np.testing.assert_allclose(weighted.start, kept.start, atol=1e-7)
    np.testing.assert_allclose(weighted.counts, kept.counts, atol=1e-7)


def _tiny_problem():
    mdp = grid_mdp(3, 3, moves=8, horizon=4)
    feats = jax.random.normal(jax.random.key(0), (9, 3))

    def reward_fn(theta, inputs):
        return jnp.tanh(inputs @ theta["w1"]) @ theta["w2"]

    k1, k2 = jax.random.split(jax.random.key(1))
    theta = {"w1": 0.5 * jax.random.normal(k1, (3, 4)), "w2": jax.random.normal(k2, (4,))}
    _, lp = planning.soft_value_iteration(mdp, -jnp.abs(feats[:, 0]) * 3)
    s_tr, _ = planning.sample_trajectories(jax.random.key(2), mdp, lp, 2)
    s_te, _ = planning.sample_trajectories(jax.random.key(3), mdp, lp, 3)
    task = maml.MetaTask(train=maml.demo_target(mdp, feats, s_tr),
                         test=maml.demo_target(mdp, feats * 0.9, s_te))
    return mdp, reward_fn, theta, task


@pytest.mark.parametrize("inner_steps", [1, 3])
def test_meta_gradient_matches_finite_differences(inner_steps):
    mdp, reward_fn, theta, task = _tiny_problem()

    @jax.jit  # one compile for the 2 x P evaluations below
    def f(th):
        return maml.meta_loss(th, mdp, reward_fn, task, inner_steps=inner_steps, inner_lr=0.2)

    grad = ravel_pytree(jax.grad(f)(theta))[0]
    flat, unravel = ravel_pytree(theta)
    eps = 1e-6
    fd = np.array([(f(unravel(flat + eps * e)) - f(unravel(flat - eps * e))) / (2 * eps)
                   for e in np.eye(flat.size)])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_first_and_second_order_meta_gradients_differ():
    mdp, reward_fn, theta, task = _tiny_problem()
    grads = [ravel_pytree(jax.grad(lambda th, fo=fo: maml.meta_loss(
        th, mdp, reward_fn, task, inner_steps=1, inner_lr=0.2, first_order=fo))(theta))[0]
        for fo in (False, True)]
    assert float(jnp.abs(grads[0] - grads[1]).max()) > 1e-3
    # With no inner step size, both reduce to the plain gradient of the test loss.
    plain = ravel_pytree(jax.grad(lambda th: maml.irl_loss(th, mdp, reward_fn, task.test))(
        theta))[0]
    zero = ravel_pytree(jax.grad(lambda th: maml.meta_loss(
        th, mdp, reward_fn, task, inner_steps=1, inner_lr=0.0))(theta))[0]
    np.testing.assert_allclose(zero, plain, rtol=1e-10)


def test_adaptation_lowers_the_training_loss():
    mdp, reward_fn, theta, task = _tiny_problem()
    before = maml.irl_loss(theta, mdp, reward_fn, task.train)
    phi = maml.adapt(theta, mdp, reward_fn, task.train, inner_steps=5, inner_lr=0.1)
    assert float(maml.irl_loss(phi, mdp, reward_fn, task.train)) < float(before)


@pytest.mark.parametrize("task_map", ["unroll", "vmap", "map"])
def test_batched_meta_loss_modes_agree_and_compile_once(task_map):
    chex.clear_trace_counter()  # parametrized lambdas may reuse an id
    mdp, reward_fn, theta, task = _tiny_problem()
    tasks = jax.tree_util.tree_map(lambda x: jnp.stack([x, x * 1.0, x]), task)
    counted = chex.assert_max_traces(lambda th, ts: maml.batch_meta_loss(
        th, mdp, reward_fn, ts, inner_steps=1, inner_lr=0.2, task_map=task_map), n=1)
    f = jax.jit(jax.grad(counted))
    g = f(theta, tasks)
    f(jax.tree_util.tree_map(lambda x: x + 0.01, theta), tasks)  # new values: no retrace
    single = jax.grad(lambda th: maml.meta_loss(th, mdp, reward_fn, task, inner_steps=1,
                                                 inner_lr=0.2))(theta)
    for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(single),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9)
    with pytest.raises(ValueError, match="task_map"):
        maml.batch_meta_loss(theta, mdp, reward_fn, tasks, inner_steps=1, inner_lr=0.1,
                             task_map="pmap")


def test_demo_target_is_the_nll_of_the_demos():
    mdp, reward_fn, theta, task = _tiny_problem()
    from jmandril import irl

    _, lp = planning.soft_value_iteration(mdp, jnp.zeros(9))
    states, actions = planning.sample_trajectories(jax.random.key(9), mdp, lp, 4)
    target = maml.demo_target(mdp, None, states)
    reward = jax.random.normal(jax.random.key(4), (9,))
    np.testing.assert_allclose(
        maml.irl_loss(reward, mdp, lambda p, _: p, target),
        irl.maxent_nll(mdp, reward, states, actions), rtol=1e-10)


@pytest.mark.parametrize("chunk", [0, 1, 3])
def test_the_training_gradient_equals_value_and_grad_of_the_batch_meta_loss(chunk):
    from jmandril import parallel

    mdp, reward_fn, theta, task = _tiny_problem()
    tasks = jax.tree_util.tree_map(lambda x: jnp.stack([x, x * 0.5, x * 2.0]), task)
    kwargs = dict(inner_steps=2, inner_lr=0.2)

    def slot_loss(params, key, t, slot):
        del key, slot  # the tasks are given, not drawn
        return maml.meta_loss(params, mdp, reward_fn, t, **kwargs)

    f = parallel.make_value_and_grad(slot_loss, parallel.make_mesh(1, 3), batch_size=3,
                                     chunk=chunk)
    loss, grads = f(theta, jax.random.key(0), tasks)
    ref_loss, ref_grads = jax.value_and_grad(maml.batch_meta_loss)(
        theta, mdp, reward_fn, tasks, **kwargs)
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-10)
    for a, b in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref_grads),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9)
    if chunk == 1:
        with pytest.raises(ValueError, match="must divide"):
            parallel.make_value_and_grad(slot_loss, parallel.make_mesh(1, 3), batch_size=3,
                                         chunk=2)



@pytest.mark.parametrize("kind", ["democond", "lstm"])
def test_briefly_trained_conditional_net_finds_the_goal_the_demos_show(kind):
    # conditional_check.py: a two-colour family where only the demos' environment says
    # which unit is the goal; trained as the experiment trains them, each net must rank
    # the goal above the other unit on >= 90% of held-out tasks in new layouts, where a
    # net blind to the demos gets about half (checked there too). A subprocess, for
    # XLA's default optimisation (the suite's level 0 runs this training ~15x slower).
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    script = Path(__file__).with_name("conditional_check.py")
    proc = subprocess.run([sys.executable, str(script), kind], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["conditional"] >= 0.9, result
    assert result["blind"] <= 0.75, result
