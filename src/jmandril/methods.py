"""The four SpriteWorld methods as (net, inputs, training objective) triples.

A split of the data set lives on the device as `DeviceSplit`. For training, the
meta-train split is laid out in strata [B, K, ...], one per batch slot, sharded over
devices (`jmandril.parallel`); each slot draws its task inside `jit` with its own key,
so no host round trip happens per step.

  mandril   Table 2 CNN on the image; MAML meta-objective (`maml.batch_meta_loss`).
  pretrain  the same CNN trained on every meta-train task's loss (averaged gradient),
            fine-tuned per test task with the same inner rule.
  democond  the CNN with the demos' visitation map as a fourth channel; no inner loop.
  lstm      the CNN with an LSTM-predicted spatial map as a fourth channel.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jmandril import maml, nets, parallel, planning
from jmandril.config import Config
from jmandril.envs.spriteworld import dataset as dataset_lib
from jmandril.envs.spriteworld import symmetry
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


def _device_fields(split: dataset_lib.Split) -> dict[str, np.ndarray]:
    return dict(
        image=split.image,
        init=split.init,
        cost=split.cost,
        expert_counts=split.expert_visitations[:, :, :-1].sum(2),
        demo_states=split.demo_states.astype(np.int32),
    )


def to_device(split: dataset_lib.Split, limit: int | None = None) -> DeviceSplit:
    """Puts a split (its first `limit` tasks) on the default device."""
    n = split.num_tasks if limit is None else min(limit, split.num_tasks)
    return DeviceSplit(**{k: jnp.asarray(v[:n]) for k, v in _device_fields(split).items()})


def make_net(method: str, cfg: Config):
    widths, eq = tuple(cfg.widths), cfg.equivariant
    if method in ("mandril", "pretrain"):
        scales = cfg.layer_scales and method == "mandril"  # a learned inner rate per layer
        return nets.RewardCNN(widths, equivariant=eq, layer_scales=scales)
    if method == "democond":
        return nets.DemoConditionalCNN(widths, equivariant=eq)
    if method == "lstm":
        return nets.LSTMConditionalCNN(widths, hidden=cfg.lstm_hidden,
                                       embedding=cfg.lstm_embedding, equivariant=eq)
    raise ValueError(f"unknown method {method!r}.")


def is_conditional(method: str) -> bool:
    return method in ("democond", "lstm")


def reward_fn(method: str, cfg: Config):
    """Returns (params, inputs) -> reward [S] for the method's net."""
    net, norm = make_net(method, cfg), cfg.input_norm
    if is_conditional(method):
        return lambda params, inputs: net.apply(
            params, nets.image_to_input(inputs[0], norm), inputs[1])
    return lambda params, image: net.apply(params, nets.image_to_input(image, norm))


def init_params(method: str, cfg: Config, key: jax.Array):
    net = make_net(method, cfg)
    image = jnp.zeros((80, 80, 3))
    if is_conditional(method):
        return net.init(key, image, jnp.zeros((1, task_lib.HORIZON + 1), jnp.int32))
    return net.init(key, image)


def sample_slot(
    key: jax.Array, stratum: DeviceSplit, cfg: Config
) -> tuple[maml.MetaTask, jax.Array]:
    """Draws one batch slot's task from its stratum (no host round trip; jittable).

    Args:
      key: the slot's key (`fold_in(step_key, slot)`).
      stratum: the slot's candidate tasks, leaves [K, ...].

    Returns:
      task: MetaTask; train target per cfg.d_tr, test target per cfg.d_test.
      train_states: [cfg.train_demos, T+1] the D_tr demos (the conditional models'
        extra input).
    """
    mdp = task_lib.spriteworld_mdp()
    key_task, key_demos = jax.random.split(key)
    i = jax.random.randint(key_task, (), 0, stratum.num_tasks)
    images = [stratum.image[i, env] for env in (0, 1)]
    # Per-cell maps move with the augmentation: start, expert counts, true cost.
    maps = [jnp.stack([stratum.init[i, env], stratum.expert_counts[i, env],
                       stratum.cost[i, env]]) for env in (0, 1)]
    demo_states = [stratum.demo_states[i, env] for env in (0, 1)]
    if cfg.augment != "none":  # one symmetry for the whole task (both environments)
        # fold_in, not a third split: runs without augmentation keep their keys.
        k = symmetry.draw(jax.random.fold_in(key, 1), cfg.augment)
        for env in (0, 1):
            images[env], maps[env], demo_states[env] = symmetry.transform(
                k, images[env], maps[env], demo_states[env])
    half = stratum.num_demos // 2  # demos [0, half) adapt; [half, K) are disjoint, for D_test
    pick = jax.random.choice(key_demos, half, (cfg.train_demos,), replace=False)
    states = demo_states[0][pick]
    if cfg.d_tr == "demos":
        train = maml.demo_target(mdp, images[0], states)
    elif cfg.d_tr == "expert_starts":
        train = expert_target_from_starts(mdp, images[0], maps[0][2], states[:, 0])
    else:
        train = maml.IRLTarget(images[0], maps[0][0], maps[0][1])
    if cfg.d_test == "same_env":
        test = maml.demo_target(mdp, images[0], demo_states[0][half:])
    else:
        test = maml.IRLTarget(images[1], maps[1][0], maps[1][1])
    return maml.MetaTask(train=train, test=test), states


def expert_target_from_starts(mdp, inputs, cost: jax.Array, starts: jax.Array
                              ) -> maml.IRLTarget:
    """The demos of `starts` in expectation: the expert's exact counts from them.

    What `maml.demo_target` of demos sampled from these start states estimates, without
    the sampling noise: the expert (the soft-optimal policy of the true reward, as the
    data's demos are drawn) is planned here and pushed forward from the starts.

    Args:
      cost: [S] the environment's true cost; starts: [n] int start states.
    """
    chex.assert_rank(starts, 1)
    start = jax.nn.one_hot(starts, mdp.num_states, dtype=cost.dtype).mean(0)
    task_mdp = mdp.replace(init=start)
    _, log_policy = planning.soft_value_iteration(task_mdp, -cost)
    return maml.IRLTarget(inputs, start, planning.visitation_counts(task_mdp, log_policy))


def task_loss(method: str, cfg: Config):
    """Returns loss(params, task, train_states) -> scalar: one task's training loss."""
    mdp = task_lib.spriteworld_mdp()
    fn = reward_fn(method, cfg)

    def loss(params, task: maml.MetaTask, train_states: jax.Array) -> jax.Array:
        if method == "mandril":
            return maml.meta_loss(params, mdp, fn, task, inner_steps=cfg.inner_steps,
                                  inner_lr=cfg.inner_lr, first_order=cfg.first_order)
        if method == "pretrain":  # one net fitted to both of every task's environments
            return 0.5 * (maml.irl_loss(params, mdp, fn, task.train)
                          + maml.irl_loss(params, mdp, fn, task.test))
        # Conditional models: D_tr's demos are an input; the loss is D_test's.
        inputs = (task.test.inputs, train_states)
        return maml.irl_loss(params, mdp, fn, task.test.replace(inputs=inputs))

    return loss


def slot_loss(method: str, cfg: Config) -> parallel.SlotLoss:
    """The loss of one meta-batch slot: sample its task, then `task_loss`."""
    loss = task_loss(method, cfg)

    def fn(params, key, stratum: DeviceSplit, slot):
        task, train_states = sample_slot(jax.random.fold_in(key, slot), stratum, cfg)
        return loss(params, task, train_states)

    return fn


def load_train_strata(data_dir: str, cfg: Config, mesh) -> DeviceSplit:
    """Loads this process's strata of meta-train as global [B, K, ...] arrays.

    Only the rows of the slots on this process's devices are read from disk.
    """
    manifest = dataset_lib.read_manifest(data_dir)
    num_tasks = manifest["splits"]["meta_train"]["num_tasks"]
    if cfg.batch_size > num_tasks:
        raise ValueError(f"batch_size {cfg.batch_size} exceeds the {num_tasks} meta-train "
                         "tasks.")
    rows = parallel.strata_rows(num_tasks, cfg.batch_size)
    start, stop = parallel.local_slot_range(mesh, cfg.batch_size)
    local = rows[start:stop]  # [B_local, K]
    wanted = np.unique(local)
    split = dataset_lib.load_split(data_dir, "meta_train", rows=wanted)
    where = np.searchsorted(wanted, local)  # position of each row in `wanted`
    fields = _device_fields(split)
    return DeviceSplit(**parallel.shard_slots(
        {k: v[where] for k, v in fields.items()}, mesh, cfg.batch_size))


def value_and_grad_fn(method: str, cfg: Config, mesh):
    """Returns f(params, key, strata) -> (loss, grads) of the method's objective.

    The B slots are split over the mesh's devices (`parallel.make_value_and_grad`),
    cfg.task_chunk slots per device per compiled call (bounded memory and compile on
    the CPU), batched by cfg.task_map. Every method takes the config's: on XLA:CPU,
    "unroll" runs even the baselines' steps, whose slots share their parameters, about
    3 times faster than "vmap" (`jmandril bench batching`).
    """
    return parallel.make_value_and_grad(
        slot_loss(method, cfg), mesh, batch_size=cfg.batch_size, chunk=cfg.task_chunk,
        task_map=cfg.task_map)
