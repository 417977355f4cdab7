"""The four SpriteWorld methods as (net, inputs, training objective) triples.

A split of the data set lives on the device as `DeviceSplit`; batches are drawn from
it inside `jit` with an explicit key, so no host round trip happens per step.

  mandril   Table 2 CNN on the image; MAML meta-objective (`maml.batch_meta_loss`).
  pretrain  the same CNN trained on every meta-train task's loss (averaged gradient),
            fine-tuned per test task with the same inner rule.
  democond  the CNN with the demos' visitation map as a fourth channel; no inner loop.
  lstm      the CNN with an LSTM-predicted spatial map as a fourth channel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jmandril import maml, nets
from jmandril.config import Config
from jmandril.envs.spriteworld import dataset as dataset_lib
from jmandril.envs.spriteworld import task as task_lib


@struct.dataclass
class DeviceSplit:
    """A split on the device. N tasks, E = 2 environments, K demos.

    Attributes:
      image: [N, E, 80, 80, 3] uint8.
      init: [N, E, S] float32.
      cost: [N, E, S] float32.
      expert_counts: [N, E, S] float32, the expert's counts over t = 0..T-1.
      demo_states: [N, E, K, T+1] int32.
    """

    image: jax.Array
    init: jax.Array
    cost: jax.Array
    expert_counts: jax.Array
    demo_states: jax.Array

    @property
    def num_tasks(self) -> int:
        return self.image.shape[0]

    @property
    def num_demos(self) -> int:
        return self.demo_states.shape[2]


def to_device(split: dataset_lib.Split, limit: int | None = None) -> DeviceSplit:
    n = split.num_tasks if limit is None else min(limit, split.num_tasks)
    return DeviceSplit(
        image=jnp.asarray(split.image[:n]),
        init=jnp.asarray(split.init[:n]),
        cost=jnp.asarray(split.cost[:n]),
        expert_counts=jnp.asarray(split.expert_visitations[:n, :, :-1].sum(2)),
        demo_states=jnp.asarray(split.demo_states[:n].astype(np.int32)),
    )


def make_net(method: str, cfg: Config):
    widths = tuple(cfg.widths)
    if method in ("mandril", "pretrain"):
        return nets.RewardCNN(widths)
    if method == "democond":
        return nets.DemoConditionalCNN(widths)
    if method == "lstm":
        return nets.LSTMConditionalCNN(widths, hidden=cfg.lstm_hidden,
                                       embedding=cfg.lstm_embedding)
    raise ValueError(f"unknown method {method!r}.")


def is_conditional(method: str) -> bool:
    return method in ("democond", "lstm")


def reward_fn(method: str, cfg: Config):
    """Returns (params, inputs) -> reward [S] for the method's net."""
    net = make_net(method, cfg)
    if is_conditional(method):
        return lambda params, inputs: net.apply(params, nets.image_to_input(inputs[0]),
                                                inputs[1])
    return lambda params, image: net.apply(params, nets.image_to_input(image))


def init_params(method: str, cfg: Config, key: jax.Array):
    net = make_net(method, cfg)
    image = jnp.zeros((80, 80, 3))
    if is_conditional(method):
        return net.init(key, image, jnp.zeros((1, task_lib.HORIZON + 1), jnp.int32))
    return net.init(key, image)


def sample_meta_batch(
    key: jax.Array, data: DeviceSplit, cfg: Config
) -> tuple[maml.MetaTask, jax.Array]:
    """Draws a meta-batch of cfg.batch_size tasks (no host round trip; jittable).

    Returns:
      tasks: MetaTask with leading axis B; train targets per cfg.d_tr, test targets
        per cfg.d_test.
      train_states: [B, cfg.train_demos, T+1] the D_tr demos (the conditional
        models' extra input).
    """
    mdp = task_lib.spriteworld_mdp()
    key_tasks, key_demos = jax.random.split(key)
    idx = jax.random.choice(key_tasks, data.num_tasks, (cfg.batch_size,), replace=False)
    half = data.num_demos // 2  # demos [0, half) adapt; [half, K) are disjoint, for D_test

    def one(i, key):
        pick = jax.random.choice(key, half, (cfg.train_demos,), replace=False)
        states = data.demo_states[i, 0, pick]
        if cfg.d_tr == "demos":
            train = maml.demo_target(mdp, data.image[i, 0], states)
        else:
            train = maml.IRLTarget(data.image[i, 0], data.init[i, 0], data.expert_counts[i, 0])
        if cfg.d_test == "same_env":
            test = maml.demo_target(mdp, data.image[i, 0], data.demo_states[i, 0, half:])
        else:
            test = maml.IRLTarget(data.image[i, 1], data.init[i, 1], data.expert_counts[i, 1])
        return maml.MetaTask(train=train, test=test), states

    return jax.vmap(one)(idx, jax.random.split(key_demos, cfg.batch_size))


def objective(method: str, cfg: Config):
    """Returns loss(params, key, data) -> scalar: the method's training objective."""
    mdp = task_lib.spriteworld_mdp()
    fn = reward_fn(method, cfg)

    def per_target(params, targets):
        return jnp.mean(jax.vmap(lambda t: maml.irl_loss(params, mdp, fn, t))(targets))

    def loss(params, key, data: DeviceSplit):
        tasks, train_states = sample_meta_batch(key, data, cfg)
        if method == "mandril":
            return maml.batch_meta_loss(
                params, mdp, fn, tasks, inner_steps=cfg.inner_steps, inner_lr=cfg.inner_lr,
                first_order=cfg.first_order, task_map=cfg.task_map,
            )
        if method == "pretrain":  # one net fitted to every task's environments
            both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]),
                                          tasks.train, tasks.test)
            return per_target(params, both)
        # Conditional models: D_tr's demos are an input; the loss is D_test's.
        return per_target(params, tasks.test.replace(inputs=(tasks.test.inputs, train_states)))

    return loss


def value_and_grad_fn(method: str, cfg: Config, data: DeviceSplit):
    """Returns f(params, key) -> (loss, grads) of the method's objective on `data`.

    MandRIL's runs `maml.make_meta_value_and_grad` over cfg.task_chunk tasks per
    compiled call (bounded memory on the CPU); the others are one jitted call.
    """
    if method != "mandril":
        loss = objective(method, cfg)
        return jax.jit(lambda params, key: jax.value_and_grad(loss)(params, key, data))
    mdp = task_lib.spriteworld_mdp()
    sample = jax.jit(lambda key: sample_meta_batch(key, data, cfg)[0])
    meta = maml.make_meta_value_and_grad(
        mdp, reward_fn(method, cfg), inner_steps=cfg.inner_steps, inner_lr=cfg.inner_lr,
        first_order=cfg.first_order, task_map=cfg.task_map, chunk=cfg.task_chunk or None,
    )
    return lambda params, key: meta(params, sample(key))
