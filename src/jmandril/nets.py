"""Reward nets (Flax Linen, Glorot init): the SpriteWorld CNN of Table 2 and the two
demo-conditional baselines.

Every net maps one task's inputs to a reward per state, [S] with S = 400 for the
80x80 SpriteWorld image on the 20x20 grid. Batch over tasks with `jax.vmap` of
`model.apply` at the call site.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

GLOROT = nn.initializers.glorot_uniform()
_DN = ("NHWC", "HWIO", "NHWC")


# Convolution with hand-closed derivatives of every order.
#
# MAML differentiates through the inner gradient, so it needs derivatives of the
# convolution's own backward passes. JAX's transpose rules express those as
# convolutions with permuted dimensions and dilations that XLA:CPU runs through a
# slow generic path (a second-order meta-step was ~4x slower than PyTorch). The
# three linear maps below -- forward, input-gradient and kernel-gradient -- are each
# other's transposes, so each one's VJP is written with the other two, and every
# derivative of any order stays on the three fast, standard forms.


def _conv(x, w, stride, pad):
    return lax.conv_general_dilated(
        x, w, (stride, stride), ((pad, pad), (pad, pad)), dimension_numbers=_DN
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv2d(x: jax.Array, w: jax.Array, stride: int, pad: int) -> jax.Array:
    """Returns the convolution of x [N, H, W, C] with w [kh, kw, C, F] (NHWC, HWIO)."""
    return _conv(x, w, stride, pad)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_dx(dy, w, stride, pad, x_shape):
    like = jax.ShapeDtypeStruct(x_shape, dy.dtype)
    return jax.linear_transpose(lambda x: _conv(x, w, stride, pad), like)(dy)[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_dw(x, dy, stride, pad, w_shape):
    like = jax.ShapeDtypeStruct(w_shape, dy.dtype)
    return jax.linear_transpose(lambda w: _conv(x, w, stride, pad), like)(dy)[0]


def _conv2d_fwd(x, w, stride, pad):
    return _conv(x, w, stride, pad), (x, w)


def _conv2d_bwd(stride, pad, res, g):
    x, w = res
    return _conv_dx(g, w, stride, pad, x.shape), _conv_dw(x, g, stride, pad, w.shape)


def _conv_dx_fwd(dy, w, stride, pad, x_shape):
    return _conv_dx(dy, w, stride, pad, x_shape), (dy, w)


def _conv_dx_bwd(stride, pad, x_shape, res, u):
    dy, w = res
    return conv2d(u, w, stride, pad), _conv_dw(u, dy, stride, pad, w.shape)


def _conv_dw_fwd(x, dy, stride, pad, w_shape):
    return _conv_dw(x, dy, stride, pad, w_shape), (x, dy)


def _conv_dw_bwd(stride, pad, w_shape, res, v):
    x, dy = res
    return _conv_dx(dy, v, stride, pad, x.shape), conv2d(x, v, stride, pad)


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)
_conv_dx.defvjp(_conv_dx_fwd, _conv_dx_bwd)
_conv_dw.defvjp(_conv_dw_fwd, _conv_dw_bwd)


def strided_conv2d(x: jax.Array, w: jax.Array, stride: int, pad: int) -> jax.Array:
    """`conv2d` of x [N, H, W, C] with w [k, k, C, F], the same function, where a
    stride-2 convolution with an even k (and an even padded size) runs as a stride-1
    one on the space-to-depth image [N, (H + 2 pad) / 2, ., 4C] with the kernel
    [k / 2, k / 2, 4C, F].

    Why: the input-gradient of a strided convolution, and so every second-order term
    through it, is a dilated convolution that XLA:CPU runs on a slow generic path
    (the paper CNN's conv2: 3.3x its forward pass); at stride 1 all of its derivatives
    stay on the fast form. Output pixel o reads padded input 2o + d, d = 2a + i, so
    block (a, i) of the kernel meets phase i of the image.
    """
    k = w.shape[0]
    n, h, wd, c = x.shape
    if stride != 2 or k % 2 or (h + 2 * pad) % 2 or (wd + 2 * pad) % 2:
        return conv2d(x, w, stride, pad)
    f = w.shape[-1]
    xp = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    hh, ww = (h + 2 * pad) // 2, (wd + 2 * pad) // 2
    xs = xp.reshape(n, hh, 2, ww, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, hh, ww, 4 * c)
    ws = w.reshape(k // 2, 2, k // 2, 2, c, f).transpose(0, 2, 1, 3, 4, 5)
    return conv2d(xs, ws.reshape(k // 2, k // 2, 4 * c, f), 1, 0)


# A gathered linear map with hand-closed derivatives (the Houses net's first MLP layer).
#
# z = rows @ kernel, rows [V, P * C] the rows of table [U, C] that index [V, P] names,
# flattened per view. Autodiff's kernel gradient contracts only the V ~ 280 views into
# a [P * C, K] ~ [24576, 128] output, a shape XLA:CPU runs at a quarter of its matmul
# speed (experiments/bench/xla_cpu_shapes.py). Split into blocks of pixels, gathered
# straight into that layout, it is a batched matmul that runs fast (the net's gradient
# 1.8x faster: docs/benchmarks.md). As for the convolutions, the three bilinear maps
# are each other's transposes, so every derivative of any order stays on them.

_PIXEL_BLOCKS = 8


def _gathered(table, index, kernel):
    return table[index].reshape(index.shape[0], -1) @ kernel


@jax.custom_vjp
def gathered_linear(table: jax.Array, index: jax.Array, kernel: jax.Array) -> jax.Array:
    """[V, K] = table[index] (flattened per row, [V, P * C]) @ kernel [P * C, K], for
    table [U, C] and int index [V, P]; the same function as the expression."""
    chex.assert_rank([table, index, kernel], [2, 2, 2])
    chex.assert_type(index, int)
    chex.assert_shape(kernel, (index.shape[1] * table.shape[1], None))
    return _gathered(table, index, kernel)


@jax.custom_vjp
def _gathered_dkernel(table, index, dz):
    """[P * C, K]: the kernel-gradient of `gathered_linear` for output cotangent dz."""
    v, p = index.shape
    b = _PIXEL_BLOCKS if p % _PIXEL_BLOCKS == 0 else 1
    rows = table[index.reshape(v, b, p // b).transpose(1, 0, 2)].reshape(b, v, -1)
    return jnp.einsum("bvd,vk->bdk", rows, dz).reshape(-1, dz.shape[-1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _gathered_dtable(dz, index, kernel, num_rows):
    """[U, C]: the table-gradient of `gathered_linear` for output cotangent dz."""
    v, p = index.shape
    d = (dz @ kernel.T).reshape(v * p, -1)
    return jnp.zeros((num_rows, d.shape[-1]), d.dtype).at[index.reshape(-1)].add(d)


def _gathered_fwd(table, index, kernel):
    return _gathered(table, index, kernel), (table, index, kernel)


def _gathered_bwd(res, g):
    table, index, kernel = res
    return (_gathered_dtable(g, index, kernel, table.shape[0]), None,
            _gathered_dkernel(table, index, g))


def _gathered_dkernel_fwd(table, index, dz):
    return _gathered_dkernel(table, index, dz), (table, index, dz)


def _gathered_dkernel_bwd(res, u):
    table, index, dz = res
    return (_gathered_dtable(dz, index, u, table.shape[0]), None,
            gathered_linear(table, index, u))


def _gathered_dtable_fwd(dz, index, kernel, num_rows):
    return _gathered_dtable(dz, index, kernel, num_rows), (dz, index, kernel)


def _gathered_dtable_bwd(num_rows, res, t):
    dz, index, kernel = res
    return gathered_linear(t, index, kernel), None, _gathered_dkernel(t, index, dz)


gathered_linear.defvjp(_gathered_fwd, _gathered_bwd)
_gathered_dkernel.defvjp(_gathered_dkernel_fwd, _gathered_dkernel_bwd)
_gathered_dtable.defvjp(_gathered_dtable_fwd, _gathered_dtable_bwd)


class Conv(nn.Module):
    """A 2-D convolution layer with `strided_conv2d`; the same parameters as `nn.Conv`.

    Attributes:
      features: output channels F.
      kernel_size: k (square kernels).
      stride: stride in both directions.
      padding: zero padding on each side.
      use_bias: whether to add a learned bias.
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k = self.kernel_size
        kernel = self.param("kernel", GLOROT, (k, k, x.shape[-1], self.features), jnp.float32)
        y = strided_conv2d(x, kernel.astype(x.dtype), self.stride, self.padding)
        if not self.use_bias:
            return y
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        return y + bias.astype(x.dtype)


class RewardCNN(nn.Module):
    """Table 2: Conv(256-8x8-2) Conv(128-4x4-2) Conv(64-3x3-1) Conv(64-3x3-1) Conv(1-1x1-1),
    the last without a bias (see below).

    Paddings 3 and 1 on the strided convs take 80x80 to 40x40 to 20x20, one output per
    grid cell (the same as the PyTorch reference in shared/peers).

    Attributes:
      widths: channels of the four hidden convs.
    """

    widths: Sequence[int] = (256, 128, 64, 64)

    @nn.compact
    def __call__(self, image: jax.Array, film: jax.Array | None = None) -> jax.Array:
        """Maps an image [80, 80, C] (float, ~[0, 1]) to rewards [400].

        `film` [2 * widths[3]] (optional) modulates the last hidden layer,
        h -> h * (1 + gamma) + beta (FiLM, Perez et al. 2018): the conditional
        baselines' task embedding enters here.
        """
        chex.assert_rank(image, 3)
        w1, w2, w3, w4 = self.widths
        x = nn.relu(Conv(w1, 8, stride=2, padding=3)(image[None]))
        x = nn.relu(Conv(w2, 4, stride=2, padding=1)(x))
        x = nn.relu(Conv(w3, 3, padding=1)(x))
        x = nn.relu(Conv(w4, 3, padding=1)(x))
        if film is not None:
            chex.assert_shape(film, (2 * w4,))
            gamma, beta = jnp.split(film, 2)
            x = x * (1.0 + gamma) + beta
        # No bias on the reward: with a fixed horizon the MaxEnt loss is invariant to a
        # constant shift of the reward, so that bias's gradient is exactly zero in
        # theory and rounding noise in practice, which Adam's normalised steps would
        # turn into a random walk (and runs on different device counts would differ).
        x = Conv(1, 1, use_bias=False)(x)
        return x.reshape(-1)


class Trunk(nn.Module):
    """The four hidden convolutions of Table 2 (the same shapes as RewardCNN's), for
    the conditional baselines' demo encoders: [80, 80, C] -> [20, 20, widths[3]]."""

    widths: Sequence[int] = (256, 128, 64, 64)

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        chex.assert_rank(image, 3)
        w1, w2, w3, w4 = self.widths
        x = nn.relu(Conv(w1, 8, stride=2, padding=3)(image[None]))
        x = nn.relu(Conv(w2, 4, stride=2, padding=1)(x))
        x = nn.relu(Conv(w3, 3, padding=1)(x))
        return nn.relu(Conv(w4, 3, padding=1)(x))[0]


def demo_weights(demo_states: jax.Array, weights: jax.Array | None) -> jax.Array:
    """The demos' weights [N] (sum 1): `weights`, else uniform. Zero weights mask out
    padding demos, so one shape serves every number of demos inside `jit`."""
    n = demo_states.shape[0]
    if weights is None:
        return jnp.full((n,), 1.0 / n, jnp.float32)
    chex.assert_shape(weights, (n,))
    return weights


def visitation_channel(demo_states: jax.Array, weights: jax.Array | None = None, *,
                       grid: int = 20, image_px: int = 80):
    """Returns the demos' state-visitation map, a fraction of the T+1 steps per cell
    (weighted mean over demos), upsampled bilinearly, [image_px, image_px, 1].

    Args:
      demo_states: [N, T+1] int states of N demos (all T+1 states are counted).
      weights: [N] demo weights summing to 1 (default: uniform).
    """
    chex.assert_rank(demo_states, 2)
    w = demo_weights(demo_states, weights)
    onehot = jax.nn.one_hot(demo_states, grid * grid)  # [N, T+1, S]
    counts = jnp.einsum("n,nts->s", w, onehot) / demo_states.shape[1]
    counts = counts.reshape(grid, grid, 1)
    return jax.image.resize(counts, (image_px, image_px, 1), method="bilinear")


def _film(embedding: jax.Array, width: int) -> jax.Array:
    # Glorot, not zero-initialised: a zero FiLM layer passes no gradient to the encoder,
    # and on a two-colour test family the nets then sat about twice as long at chance.
    return nn.Dense(2 * width, kernel_init=GLOROT, param_dtype=jnp.float32)(embedding)


class DemoConditionalCNN(nn.Module):
    """The demo-conditional baseline: the demos are encoded *with their own
    environment*. A trunk reads the demo environment's image and its visitation map
    (4 channels); its features pooled over the whole grid and over the visited cells
    (weighted by visits) and a dense layer give a task embedding, which conditions the
    reward CNN on the scored environment's image through FiLM.

    (With the global average alone, the goal's few cells are 1% of the pool: on a
    two-colour test family the net took about three times as many steps to rank the
    goal above the other unit.)
    """

    widths: Sequence[int] = (256, 128, 64, 64)
    embedding: int = 64
    grid: int = 20

    @nn.compact
    def __call__(self, image: jax.Array, demo_image: jax.Array, demo_states: jax.Array,
                 weights: jax.Array | None = None) -> jax.Array:
        """Maps the scored image [80, 80, C], the demos' image [80, 80, C], demos
        [N, T+1] (weights [N]) to rewards [400] (for a `grid` of 20 cells a side)."""
        chex.assert_equal_shape([image, demo_image])
        vis = visitation_channel(demo_states, weights, grid=self.grid,
                                 image_px=demo_image.shape[0])
        x = jnp.concatenate([demo_image, vis], -1)
        feats = Trunk(self.widths)(x).reshape(self.grid * self.grid, -1)
        w = demo_weights(demo_states, weights)
        where = jnp.einsum("n,nts->s", w, jax.nn.one_hot(demo_states, self.grid ** 2))
        pooled = jnp.concatenate([feats.mean(0), where @ feats / demo_states.shape[1]])
        e = nn.relu(nn.Dense(self.embedding, kernel_init=GLOROT, param_dtype=jnp.float32)(
            pooled))
        return RewardCNN(self.widths)(image, film=_film(e, self.widths[3]))


class LSTMConditionalCNN(nn.Module):
    """The LSTM-conditional baseline (appendix A.1, after Zaremba et al. 2014), reading
    what the demos saw: a trunk maps the demo environment's image to features per
    cell; an LSTM reads, along each demo, the features of the cells it visits with
    their embedded (x, y); its final hidden state, averaged over demos (weighted),
    conditions the reward CNN on the scored image through FiLM.
    """

    widths: Sequence[int] = (256, 128, 64, 64)
    hidden: int = 128
    embedding: int = 64
    grid: int = 20

    @nn.compact
    def __call__(self, image: jax.Array, demo_image: jax.Array, demo_states: jax.Array,
                 weights: jax.Array | None = None) -> jax.Array:
        """Maps the scored image [80, 80, C], the demos' image [80, 80, C], demos
        [N, T+1] (weights [N]) to rewards [400]."""
        chex.assert_rank(demo_states, 2)
        chex.assert_equal_shape([image, demo_image])
        w = demo_weights(demo_states, weights)
        feats = Trunk(self.widths)(demo_image).reshape(self.grid * self.grid, -1)
        ys, xs = jnp.divmod(demo_states, self.grid)
        coords = jnp.stack([ys, xs], -1).astype(jnp.float32) / (self.grid - 1)  # [N, T+1, 2]
        # float32 like the LSTM's carry, whatever the image's precision.
        seen = jnp.concatenate([feats[demo_states], coords], -1).astype(jnp.float32)
        embedded = nn.Dense(self.embedding, kernel_init=GLOROT, param_dtype=jnp.float32)(seen)
        cell = nn.OptimizedLSTMCell(self.hidden, kernel_init=GLOROT, param_dtype=jnp.float32)
        final, _ = nn.RNN(cell, return_carry=True)(embedded)
        summary = jnp.einsum("n,nh->h", w, final[1])  # hidden state h, weighted over demos
        return RewardCNN(self.widths)(image, film=_film(summary, self.widths[3]))


class DemoMapCNN(nn.Module):
    """The demo-conditional baseline as the appendix builds it: the demos' visitation
    map, upsampled bilinearly to image size, is a fourth input channel of the same CNN
    on the scored environment's image. It never sees the demos' own environment (the
    argument is accepted, for the conditional methods' one signature, and unused), so a
    map of where the demos went says nothing about where the goal stands elsewhere."""

    widths: Sequence[int] = (256, 128, 64, 64)
    grid: int = 20

    @nn.compact
    def __call__(self, image: jax.Array, demo_image: jax.Array, demo_states: jax.Array,
                 weights: jax.Array | None = None) -> jax.Array:
        """Maps the scored image [80, 80, C] and demos [N, T+1] (weights [N]) to rewards
        [400]; `demo_image` is unused."""
        del demo_image
        vis = visitation_channel(demo_states, weights, grid=self.grid, image_px=image.shape[0])
        return RewardCNN(self.widths)(jnp.concatenate([image, vis.astype(image.dtype)], -1))


class LSTMMapCNN(nn.Module):
    """The LSTM-conditional baseline as the appendix builds it: an LSTM reads each
    demo's (x, y) positions, embedded; from its final hidden state a dense layer
    predicts a `grid` x `grid` map (weighted over demos), upsampled bilinearly to image
    size and fed to the same CNN as a fourth channel. Like `DemoMapCNN` it never sees
    the demos' own environment (`demo_image` is unused)."""

    widths: Sequence[int] = (256, 128, 64, 64)
    hidden: int = 128
    embedding: int = 64
    grid: int = 20

    @nn.compact
    def __call__(self, image: jax.Array, demo_image: jax.Array, demo_states: jax.Array,
                 weights: jax.Array | None = None) -> jax.Array:
        """Maps the scored image [80, 80, C] and demos [N, T+1] (weights [N]) to rewards
        [400]; `demo_image` is unused."""
        del demo_image
        chex.assert_rank(demo_states, 2)
        w = demo_weights(demo_states, weights)
        ys, xs = jnp.divmod(demo_states, self.grid)
        coords = jnp.stack([ys, xs], -1).astype(jnp.float32) / (self.grid - 1)  # [N, T+1, 2]
        embedded = nn.Dense(self.embedding, kernel_init=GLOROT, param_dtype=jnp.float32)(
            coords)
        cell = nn.OptimizedLSTMCell(self.hidden, kernel_init=GLOROT, param_dtype=jnp.float32)
        final, _ = nn.RNN(cell, return_carry=True)(embedded)
        maps = nn.Dense(self.grid * self.grid, kernel_init=GLOROT, param_dtype=jnp.float32)(
            final[1])  # [N, grid^2], one per demo
        spatial = jnp.einsum("n,ns->s", w, maps).reshape(self.grid, self.grid, 1)
        px = image.shape[0]
        channel = jax.image.resize(spatial, (px, px, 1), method="bilinear")
        return RewardCNN(self.widths)(jnp.concatenate([image, channel.astype(image.dtype)],
                                                      -1))


def image_to_input(image: jax.Array) -> jax.Array:
    """Maps a uint8 image [..., 80, 80, 3] to float32 in [0, 1]."""
    return image.astype(jnp.float32) / 255.0


# Houses (Table 3): Conv(16-5x5-1) Conv(32-3x3-1) MLP(32) MLP(1) on each state's panorama.


class PanoramaTrunk(nn.Module):
    """The two convolutions of Table 3 on a house's views, per distinct patch.

    Exactly the 'same'-padded convolutions of the one-hot view images (61 channels),
    evaluated once per distinct 5x5 / 7x7 patch of `envs.houses.patches` and gathered
    back to the pixels. Parameters are those of the dense layers: conv kernels
    [5, 5, 61, 16] and [3, 3, 16, 32] (HWIO, Glorot) and biases. With `per_patch`
    it returns each distinct 7x7 patch's features [U7, widths[1]] instead (the rows
    that `pixel` gathers), for `gathered_linear`.
    """

    num_classes: int = 61
    widths: tuple[int, int] = (16, 32)
    per_patch: bool = False

    @nn.compact
    def __call__(self, pixel: jax.Array, sub: jax.Array, classes5: jax.Array) -> jax.Array:
        """Maps a house's code (pixel [V, h, w], sub [U7, 9], classes5 [U5, 25]) to view
        features [V, h * w * widths[1]]."""
        chex.assert_rank([pixel, sub, classes5], [3, 2, 2])
        w1, w2 = self.widths
        k1 = self.param("conv1_kernel", GLOROT, (5, 5, self.num_classes, w1), jnp.float32)
        b1 = self.param("conv1_bias", nn.initializers.zeros, (w1,), jnp.float32)
        k2 = self.param("conv2_kernel", GLOROT, (3, 3, w1, w2), jnp.float32)
        b2 = self.param("conv2_bias", nn.initializers.zeros, (w2,), jnp.float32)
        # Label num_classes (outside the image) reads a zero row: zero padding.
        table = jnp.concatenate([k1.reshape(25, self.num_classes, w1),
                                 jnp.zeros((25, 1, w1), k1.dtype)], axis=1)
        pre1 = table[jnp.arange(25), classes5].sum(1)  # [U5, w1]
        inside = (classes5[:, 12] != self.num_classes)[:, None]  # the 5x5 patch's centre
        h1 = nn.relu(pre1 + b1) * inside  # zero outside the image: conv2's padding
        h2 = nn.relu(h1[sub].reshape(sub.shape[0], 9 * w1) @ k2.reshape(9 * w1, w2) + b2)
        return h2 if self.per_patch else h2[pixel].reshape(pixel.shape[0], -1)


class PanoramaNet(nn.Module):
    """Table 3 on every state of a house: trunk, MLP(hidden) on the panorama and the
    held category (one-hot), then `outputs` units per state.

    A pose's panorama is its cell's four views rotated to (forward, right, back,
    left), so MLP(hidden)'s panorama part is computed per view and summed per pose.
    With outputs = 1 (the reward, no bias: the MaxEnt loss is shift-invariant, see
    RewardCNN) it returns [S]; otherwise [S, outputs] (a policy's logits). Blocked
    cells' states get 0.
    """

    num_held: int
    outputs: int = 1
    hidden: int = 32
    num_classes: int = 61

    @nn.compact
    def __call__(self, code) -> jax.Array:
        """Maps a house's `PatchCode` (one house, jnp leaves) to [S] or [S, outputs]."""
        patch = PanoramaTrunk(self.num_classes, per_patch=True)(code.pixel, code.sub,
                                                                 code.classes5)
        views, d = code.pixel.shape[0], code.pixel[0].size * patch.shape[-1]
        cells = views // 4
        kernel = self.param("mlp_kernel", GLOROT, (4 * d + self.num_held, self.hidden),
                            jnp.float32)
        bias = self.param("mlp_bias", nn.initializers.zeros, (self.hidden,), jnp.float32)
        per_view = kernel[:4 * d].reshape(4, d, self.hidden).transpose(1, 0, 2)
        # The view features [V, d] are never formed: see gathered_linear.
        z = gathered_linear(patch, code.pixel.reshape(views, -1),
                            per_view.reshape(d, 4 * self.hidden))
        z = z.reshape(cells, 4, 4, self.hidden)
        # Pose (cell, heading o) sees view (o + j) % 4 in panorama slot j.
        pose = sum(jnp.roll(z[:, :, j], -j, axis=1) for j in range(4))  # [F, 4, hidden]
        held = kernel[4 * d:]  # [num_held, hidden]
        h = nn.relu(pose[None] + held[:, None, None] + bias)  # [num_held, F, 4, hidden]
        # One output layer per held category. With a shared one, the held one-hot is
        # 11 of ~98k inputs and barely moves the net's tangent kernel, so a gradient
        # step on demos changes the reward alike whatever is held, and PICK rewards
        # (hold c *and* be in room r) need many steps to separate the layers.
        head = self.param("head_kernel", GLOROT, (self.num_held, self.hidden, self.outputs),
                          jnp.float32)
        out = jnp.einsum("hfoj,hjk->hfok", h, head)
        if self.outputs > 1:
            out = out + self.param("head_bias", nn.initializers.zeros, (self.outputs,),
                                   jnp.float32)
        out = out.reshape(-1, self.outputs)
        out = jnp.concatenate([out, jnp.zeros((1, self.outputs), out.dtype)])[code.state_index]
        return out[:, 0] if self.outputs == 1 else out
