import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

from jmandril import maml, nets, planning
from jmandril.mdp import grid_mdp


@pytest.mark.parametrize("stride, pad, k", [(2, 3, 8), (2, 1, 4), (1, 1, 3), (1, 0, 1)])
def test_conv2d_matches_lax_conv_to_second_order(stride, pad, k):
    kx, kw, kv = jax.random.split(jax.random.key(0), 3)
    x = jax.random.normal(kx, (1, 12, 12, 3))
    w = 0.3 * jax.random.normal(kw, (k, k, 3, 4))

    def ref(x, w):
        return jax.lax.conv_general_dilated(x, w, (stride, stride), ((pad, pad), (pad, pad)),
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))

    def loss(conv):
        # A nonlinear scalar, so that second derivatives in x and w are not trivial.
        return lambda x, w: jnp.sum(jnp.tanh(conv(x, w)) ** 2)

    ours = loss(lambda x, w: nets.conv2d(x, w, stride, pad))
    theirs = loss(ref)
    np.testing.assert_allclose(ours(x, w), theirs(x, w), rtol=1e-5)
    for a, b in zip(jax.grad(ours, (0, 1))(x, w), jax.grad(theirs, (0, 1))(x, w), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    v = jax.random.normal(kv, w.shape)

    def hvp(f):  # second order: d/dw of <grad_w f, v>, and d/dx of the same
        return jax.grad(lambda x, w: jnp.vdot(jax.grad(f, 1)(x, w), v), (0, 1))(x, w)

    for a, b in zip(hvp(ours), hvp(theirs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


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


def test_conditional_nets_take_demos_and_return_rewards():
    image = jnp.zeros((80, 80, 3), jnp.float32)
    demos = jnp.array([[0, 21, 42, 63] + [63] * 12, [399] * 16])
    vis = nets.visitation_channel(demos)
    chex.assert_shape(vis, (80, 80, 1))
    assert float(vis[0:4, 0:4].mean()) > float(vis[40:44, 40:44].mean())
    for net in (nets.DemoConditionalCNN((4, 4, 4, 4)),
                nets.LSTMConditionalCNN((4, 4, 4, 4), hidden=8, embedding=4)):
        params = net.init(jax.random.key(0), image, demos)
        out = net.apply(params, image, demos)
        chex.assert_shape(out, (400,))
        other = net.apply(params, image, demos[:1])
        assert not np.allclose(out, other)  # the demos matter


def test_the_equivariant_cnn_is_the_orbit_average_and_moves_with_the_image():
    from jmandril.envs.spriteworld import symmetry

    image = jax.random.uniform(jax.random.key(0), (80, 80, 3))
    plain = nets.RewardCNN((4, 4, 4, 4))
    eq = nets.RewardCNN((4, 4, 4, 4), equivariant=True)
    params = plain.init(jax.random.key(1), image)
    # Same parameters; the reward is the mean of the plain net's rewards on the 8
    # transformed images, each moved back to the original cells (by a gather here).
    expected = np.mean([
        np.asarray(plain.apply(params, symmetry.transform(k, image, jnp.zeros(400), 0)[0]))
        [np.asarray(symmetry.transform(k, image, jnp.zeros(400), jnp.arange(400))[2])]
        for k in range(8)], axis=0)
    reward = eq.apply(params, image)
    chex.assert_shape(reward, (400,))
    np.testing.assert_allclose(reward, expected, rtol=1e-5, atol=1e-6)
    assert not np.allclose(reward, plain.apply(params, image), atol=1e-3)
    for k in range(8):  # r(T image) = T r(image), exactly
        moved_image, moved_reward, _ = symmetry.transform(k, image, reward, 0)
        np.testing.assert_allclose(eq.apply(params, moved_image), moved_reward,
                                   rtol=1e-5, atol=1e-6)
    cond = nets.DemoConditionalCNN((4, 4, 4, 4), equivariant=True)
    demos = jnp.array([[0, 21, 42, 63] + [63] * 12])
    cond_params = cond.init(jax.random.key(2), image, demos)
    k = 5
    moved_image, moved_reward, moved_demos = symmetry.transform(
        k, image, cond.apply(cond_params, image, demos), demos)
    np.testing.assert_allclose(cond.apply(cond_params, moved_image, moved_demos), moved_reward,
                               rtol=1e-5, atol=1e-6)


def test_layer_scales_multiply_each_layer_and_are_its_sgd_step_size():
    widths = (4, 4, 4, 4)
    net, plain = nets.RewardCNN(widths, layer_scales=True), nets.RewardCNN(widths)
    image = jax.random.uniform(jax.random.key(0), (80, 80, 3), jnp.float64)
    params = jax.tree.map(lambda x: x.astype(jnp.float64), net.init(jax.random.key(1), image))
    layers = params["params"]
    assert sorted(layers) == [f"Conv_{i}" for i in range(5)]
    assert all(float(v["log_scale"]) == 0.0 for v in layers.values())  # starts as the plain net
    raw = {"params": {k: {n: x for n, x in v.items() if n != "log_scale"}
                      for k, v in layers.items()}}
    np.testing.assert_allclose(net.apply(params, image), plain.apply(raw, image), rtol=1e-12)

    c = {f"Conv_{i}": 0.2 * (i - 2) for i in range(5)}
    params = {"params": {k: {**v, "log_scale": jnp.asarray(c[k])} for k, v in layers.items()}}
    used = {"params": {k: {n: np.exp(c[k]) * x for n, x in v.items()}
                       for k, v in raw["params"].items()}}  # every layer times e^c, by hand
    np.testing.assert_allclose(net.apply(params, image), plain.apply(used, image), rtol=1e-10)

    def loss(net_, p):  # a nonlinear scalar of the reward map
        return jax.nn.logsumexp(3.0 * net_.apply(p, image))

    # One SGD step of beta on the raw parameters moves the used ones (e^c times them) by
    # beta e^{2c} times the used parameters' gradient: a step size per layer.
    beta = 0.05
    g_raw = jax.grad(lambda p: loss(net, p))(params)["params"]
    g_used = jax.grad(lambda p: loss(plain, p))(used)["params"]
    for k, v in raw["params"].items():
        for n, x in v.items():
            stepped = np.exp(c[k]) * (x - beta * g_raw[k][n])
            np.testing.assert_allclose(
                stepped, used["params"][k][n] - beta * np.exp(2 * c[k]) * g_used[k][n],
                rtol=1e-9, atol=1e-12)


def test_the_terrain_input_norm_standardises_the_terrain_and_is_an_affine_first_layer():
    from jmandril import config, methods
    from jmandril.envs.spriteworld import terrain

    tiles = terrain.TILE_RGB.reshape(-1, 3).astype(np.float64) / 255  # every terrain pixel
    x = np.asarray(nets.image_to_input(jnp.asarray(terrain.TILE_RGB), "terrain")).reshape(-1, 3)
    np.testing.assert_allclose(x.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(x.std(0), 1, rtol=1e-5)
    dirt_sand = np.array([165, 130, 85]) / 255  # a hand-picked pixel colour
    np.testing.assert_allclose(
        nets.image_to_input(jnp.array([[[165, 130, 85]]], jnp.uint8), "terrain")[0, 0],
        (dirt_sand - tiles.mean(0)) / tiles.std(0), rtol=1e-5)
    with pytest.raises(ValueError, match="input norm must be one of"):
        nets.image_to_input(jnp.zeros((2, 2, 3), jnp.uint8), "imagenet")

    # The config routes it to every method's net.
    image = jax.random.randint(jax.random.key(0), (80, 80, 3), 0, 256).astype(jnp.uint8)
    cfg = config.Config(widths=(4, 4, 4, 4), input_norm="terrain")
    params = methods.init_params("mandril", cfg, jax.random.key(1))
    standardised = (image / 255 - tiles.mean(0)) / tiles.std(0)
    np.testing.assert_allclose(
        methods.reward_fn("mandril", cfg)(params, image),
        nets.RewardCNN((4, 4, 4, 4)).apply(params, jnp.asarray(standardised, jnp.float32)),
        rtol=1e-4, atol=1e-5)

    # Away from the zero padding, the first layer on the standardised image is a first
    # layer on the [0, 1] image with kernel K / std and bias b - sum(K mean / std).
    layer = nets.Conv(5, 8, stride=2, padding=3)
    unit = nets.image_to_input(image[None], "unit").astype(jnp.float64)
    p = jax.tree.map(lambda a: a.astype(jnp.float64), layer.init(jax.random.key(2), unit))
    p = {"params": {**p["params"], "bias": jnp.arange(5.0)}}
    k, b = p["params"]["kernel"], p["params"]["bias"]
    k_unit = k / tiles.std(0)[None, None, :, None]
    b_unit = b - jnp.einsum("hwcf,c->f", k_unit, tiles.mean(0))
    ours = layer.apply(p, (unit - tiles.mean(0)) / tiles.std(0))
    theirs = layer.apply({"params": {"kernel": k_unit, "bias": b_unit}}, unit)
    # Output i reads input rows 2i - 3 ... 2i + 4: inside the 80 px for i in 2 ... 37.
    np.testing.assert_allclose(ours[:, 2:38, 2:38], theirs[:, 2:38, 2:38], rtol=1e-9)
    assert not np.allclose(ours[:, 0], theirs[:, 0])  # the padding is where they differ


def test_the_meta_gradient_of_the_layer_scales_matches_finite_differences():
    from jmandril import config, methods
    from jmandril.envs.spriteworld import task as task_lib

    cfg = config.from_dict({"widths": [4, 4, 4, 4], "layer_scales": True})
    params = jax.tree.map(lambda x: x.astype(jnp.float64),
                          methods.init_params("mandril", cfg, jax.random.key(0)))
    assert "log_scale" not in str(jax.tree_util.tree_structure(
        methods.init_params("pretrain", cfg, jax.random.key(0))))  # MandRIL's only
    # Nonzero biases: with zero ones the ReLU net is homogeneous, and every layer's
    # scale would move the reward alike (d r / d c_i = r for each i).
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: 0.1 + 0.0 * x if "bias" in jax.tree_util.keystr(path) else x, params)
    mdp = task_lib.spriteworld_mdp().replace(init=jnp.full(400, 1 / 400))
    net = methods.make_net("mandril", cfg)
    fn = net.apply  # on float64 images (reward_fn's uint8 input is cast to float32)
    keys = jax.random.split(jax.random.key(1), 3)
    images = jax.random.uniform(keys[0], (2, 80, 80, 3), jnp.float64)
    counts = [15.0 * jax.random.dirichlet(k, jnp.ones(400)) for k in keys[1:]]
    task = maml.MetaTask(train=maml.IRLTarget(images[0], mdp.init, counts[0]),
                         test=maml.IRLTarget(images[1], mdp.init, counts[1]))

    @jax.jit
    def f(c):  # the meta-loss as a function of the 5 log-scales
        p = {"params": {k: {**v, "log_scale": c[i]}
                        for i, (k, v) in enumerate(sorted(params["params"].items()))}}
        return maml.meta_loss(p, mdp, fn, task, inner_steps=1, inner_lr=0.5)

    c = jnp.linspace(-0.3, 0.3, 5)
    grad = jax.grad(f)(c)
    eps = 1e-5
    fd = np.array([(f(c + eps * e) - f(c - eps * e)) / (2 * eps) for e in np.eye(5)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)
    assert np.abs(fd).min() > 1e-6  # every layer's scale moves the meta-loss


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


def test_the_inner_loop_and_meta_test_sgd_leave_the_meta_only_leaves_alone():
    mdp, reward_fn, theta, task = _tiny_problem()
    theta = {**theta, "log_scale": jnp.asarray(0.3)}
    scaled = lambda th, x: jnp.exp(th["log_scale"]) * reward_fn(th, x)  # noqa: E731
    assert maml.meta_only(theta) == {"w1": False, "w2": False, "log_scale": True}
    g = jax.grad(maml.irl_loss)(theta, mdp, scaled, task.train)
    assert abs(float(g["log_scale"])) > 1e-3  # it would move, were it adapted
    phi = maml.adapt(theta, mdp, scaled, task.train, inner_steps=1, inner_lr=0.2)
    assert float(phi["log_scale"]) == 0.3
    for k in ("w1", "w2"):
        np.testing.assert_allclose(phi[k], theta[k] - 0.2 * g[k], rtol=1e-12)
    tx = maml.inner_sgd(0.2)  # what meta-test adaptation runs: the same step
    updates, _ = tx.update(g, tx.init(theta), theta)
    for k, v in optax.apply_updates(theta, updates).items():
        np.testing.assert_allclose(v, phi[k], rtol=1e-12)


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


@pytest.mark.parametrize("chunk", [None, 1, 3])
def test_chunked_meta_value_and_grad_equals_value_and_grad_of_the_batch_loss(chunk):
    mdp, reward_fn, theta, task = _tiny_problem()
    tasks = jax.tree_util.tree_map(lambda x: jnp.stack([x, x * 0.5, x * 2.0]), task)
    kwargs = dict(inner_steps=2, inner_lr=0.2)
    f = maml.make_meta_value_and_grad(mdp, reward_fn, chunk=chunk, **kwargs)
    loss, grads = f(theta, tasks)
    ref_loss, ref_grads = jax.value_and_grad(maml.batch_meta_loss)(
        theta, mdp, reward_fn, tasks, **kwargs)
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-10)
    for a, b in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref_grads),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9)
    if chunk == 3:
        with pytest.raises(ValueError, match="must divide"):
            f(theta, jax.tree_util.tree_map(lambda x: x[:2], tasks))
