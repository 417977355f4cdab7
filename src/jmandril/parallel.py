"""Data-parallel meta-training over devices and hosts with JAX's own runtime.

A meta-batch has B slots. Slot j draws its task from stratum j of the meta-train set
(tasks j, j + B, j + 2B, ... wrapped modulo M), with the key `fold_in(step_key, j)`.
The strata are laid out as arrays [B, K, ...] and sharded over a 1-D mesh with axis
"tasks", so a device holds, samples and computes only its B / D slots, and a process
loads only the strata of its own devices. Because a slot's task and key do not depend
on where the slot runs, D devices compute the same meta-batch as one device: the
results differ only by the order of a floating-point sum.

Inside one jitted call, each device sums the loss and gradients of its slots
(`shard_map`) and `lax.psum` adds them over devices; `chunk` slots per device go into
one call, and a host loop over calls adds the partial sums on the devices.

Several hosts: call `initialize(coordinator, num_processes, process_id)` before any
other JAX work; the mesh then spans every process's devices.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "tasks"

# (params, key, slot_data, slot) -> scalar loss of one batch slot; slot is its global
# index in [0, B), slot_data one slot's leaves (the leading B axis removed).
SlotLoss = Callable[[chex.ArrayTree, jax.Array, chex.ArrayTree, jax.Array], jax.Array]


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Joins a multi-process JAX run (`jax.distributed.initialize`); call it first."""
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"process id {process_id} is not in [0, {num_processes}).")
    jax.distributed.initialize(coordinator, num_processes=num_processes,
                               process_id=process_id)


def make_mesh(devices: int | str, batch_size: int) -> Mesh:
    """Builds the 1-D "tasks" mesh over the first `devices` devices (or all: "auto").

    Raises ValueError, before anything compiles, when the count is impossible or does
    not divide the batch.
    """
    available = jax.devices()
    if devices == "auto":
        count = len(available)
    else:
        try:
            count = int(devices)
        except ValueError:
            raise ValueError(
                f"--devices must be a positive int or 'auto', got {devices!r}.") from None
        if not 1 <= count <= len(available):
            raise ValueError(f"--devices {count}: this run has {len(available)} device(s) "
                             f"({jax.default_backend()}).")
    if jax.process_count() > 1 and count != len(available):
        raise ValueError(f"with {jax.process_count()} processes --devices must be 'auto' or "
                         f"{len(available)} (every device of every process).")
    if batch_size % count:
        raise ValueError(f"batch_size {batch_size} does not divide across {count} devices; "
                         f"pick a device count that divides it, or change batch_size.")
    return Mesh(np.asarray(available[:count]), (AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(AXIS))


def replicate(tree: chex.ArrayTree, mesh: Mesh) -> chex.ArrayTree:
    """Places identical host values (the same on every process) on every device."""
    sharding = replicated(mesh)

    def put(x):
        x = _host(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def _host(x) -> np.ndarray:
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        x = x.addressable_data(0)
    return np.asarray(x)


def to_host(tree: chex.ArrayTree) -> chex.ArrayTree:
    """Copies replicated (or local) arrays to numpy; works on every process."""
    return jax.tree_util.tree_map(_host, tree)


def local_slot_range(mesh: Mesh, batch_size: int) -> tuple[int, int]:
    """The contiguous slots [start, stop) held by this process's devices."""
    index_map = sharded(mesh).addressable_devices_indices_map((batch_size,))
    starts = sorted(idx[0].indices(batch_size)[:2] for idx in index_map.values())
    start, stop = starts[0][0], starts[-1][1]
    if sum(b - a for a, b in starts) != stop - start:
        raise ValueError("this process's devices do not hold a contiguous block of slots.")
    return start, stop


def strata_rows(num_tasks: int, batch_size: int) -> np.ndarray:
    """Task indices of every stratum, [B, K] with K = ceil(M / B) (wrapping modulo M)."""
    per = -(-num_tasks // batch_size)
    return (np.arange(batch_size)[:, None] + batch_size * np.arange(per)[None]) % num_tasks


def shard_slots(local: chex.ArrayTree, mesh: Mesh, batch_size: int) -> chex.ArrayTree:
    """Builds global [B, ...] arrays sharded over slots from this process's rows."""
    sharding = sharded(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_process_local_data(sharding, x, (batch_size,) + x.shape[1:])

    return jax.tree_util.tree_map(put, local)


TASK_MAPS = ("auto", "unroll", "vmap", "map")
AUTO_CPU_CHUNK = 4  # tasks per compiled call that "auto" unrolls on XLA:CPU (chunk 0)


def _check_task_map(task_map: str) -> None:
    if task_map not in TASK_MAPS:
        raise ValueError(f"task_map must be 'auto', 'unroll', 'vmap' or 'map', got "
                         f"{task_map!r}.")


def resolve_layout(task_map: str, chunk: int, n: int) -> tuple[str, int]:
    """The batching that `task_map` "auto" means for `n` tasks on this backend:
    unrolled chunks on XLA:CPU (which runs the grouped convolutions of a vmap over
    per-task parameters slowly) of `chunk` tasks, else AUTO_CPU_CHUNK, cut to the
    largest divisor of n; `vmap` with `chunk` as given elsewhere (GPU, TPU). Other
    task maps come back unchanged."""
    _check_task_map(task_map)
    if task_map != "auto":
        return task_map, chunk
    if jax.default_backend() != "cpu":
        return "vmap", chunk
    want = max(1, min(chunk or AUTO_CPU_CHUNK, n))
    return "unroll", max(d for d in range(1, want + 1) if n % d == 0)


def map_tasks(fn: Callable, xs: chex.ArrayTree, task_map: str) -> chex.ArrayTree:
    """Applies `fn` to each slice of `xs` along its leading axis N; stacks the results.

    The choice matters for speed only (see `maml.batch_meta_loss`): "vmap" batches
    the tasks, so per-task parameters make grouped convolutions, which XLA:CPU runs
    slowly; "unroll" traces N copies of ordinary ones (fastest on the CPU, and N
    copies to compile); "map" (`lax.map`) compiles one, run in a loop.
    """
    _check_task_map(task_map)
    if task_map == "auto":
        task_map = "unroll" if jax.default_backend() == "cpu" else "vmap"
    if task_map == "vmap":
        return jax.vmap(fn)(xs)
    if task_map == "map":
        return jax.lax.map(fn, xs)
    size = jax.tree_util.tree_leaves(xs)[0].shape[0]
    outs = [fn(jax.tree_util.tree_map(lambda x, i=i: x[i], xs)) for i in range(size)]
    return jax.tree_util.tree_map(lambda *ys: jnp.stack(ys), *outs)


def chunked_task_map(fn: Callable, *, task_map: str, chunk: int = 0):
    """Returns g(shared, xs) = `map_tasks(lambda x: fn(shared, x), xs, task_map)`,
    jitted, run `chunk` tasks per compiled call in a host loop (0: all in one call).

    Chunks bound what one call compiles ("unroll": `chunk` copies, not N) and holds in
    memory; a last, shorter chunk compiles once more. `shared` (e.g. a whole data
    split) goes to every call whole.
    """
    _check_task_map(task_map)
    if chunk < 0:
        raise ValueError(f"chunk must be >= 0, got {chunk}.")

    @functools.partial(jax.jit, static_argnums=(3, 4))
    def call(shared, xs, start, size, how):
        part = jax.tree_util.tree_map(
            lambda x: jax.lax.dynamic_slice_in_dim(x, start, size), xs)
        return map_tasks(lambda x: fn(shared, x), part, how)

    def g(shared, xs):
        n = jax.tree_util.tree_leaves(xs)[0].shape[0]
        if n == 0:
            raise ValueError("no tasks to map over (the leading axis is empty).")
        how, size = resolve_layout(task_map, chunk, n)
        step = min(size or n, n)
        outs = [call(shared, xs, np.int32(start), min(step, n - start), how)
                for start in range(0, n, step)]
        return outs[0] if len(outs) == 1 else jax.tree_util.tree_map(
            lambda *ys: jnp.concatenate(ys), *outs)

    return g


def make_value_and_grad(
    slot_loss: SlotLoss,
    mesh: Mesh,
    *,
    batch_size: int,
    chunk: int = 0,
    task_map: str = "unroll",
):
    """Returns f(params, key, data) -> (mean loss, mean gradient) over the B slots.

    Args:
      slot_loss: the loss of one slot.
      mesh: the "tasks" mesh; D devices each run B / D slots.
      batch_size: B, the leading axis of every leaf of `data`.
      chunk: slots per device per compiled call (0: all of them in one call).
      task_map: "unroll" (a Python loop: ordinary convolutions, see
        `maml.batch_meta_loss`), "vmap" or "map", over a device's slots; "auto" picks
        by backend (`resolve_layout`).
    """
    per_device = batch_size // mesh.size
    if per_device * mesh.size != batch_size:
        raise ValueError(f"batch_size {batch_size} does not divide across {mesh.size} devices.")
    task_map, chunk = resolve_layout(task_map, chunk, per_device)
    step = min(chunk or per_device, per_device)
    if per_device % step:
        raise ValueError(f"task_chunk {step} must divide the {per_device} slots per device.")
    _check_task_map(task_map)

    def local_sum(params, key, block, slots):
        losses = map_tasks(lambda a: slot_loss(params, key, *a), (block, slots), task_map)
        return jnp.sum(losses)

    def body(acc, params, key_data, data, start):
        key = jax.random.wrap_key_data(key_data)
        block = jax.tree_util.tree_map(
            lambda x: jax.lax.dynamic_slice_in_dim(x, start, step), data)
        first = jax.lax.axis_index(AXIS) * per_device + start
        slots = first + jnp.arange(step)
        loss, grads = jax.value_and_grad(local_sum)(params, key, block, slots)
        total = jax.lax.psum((loss, grads), AXIS)
        return jax.tree_util.tree_map(jnp.add, acc, total)

    # check_vma=False: the planner's scans start from device-invariant zeros and
    # carry device-varying values, which the varying-axes type check would reject.
    call = jax.jit(jax.shard_map(
        body, mesh=mesh, in_specs=(P(), P(), P(), P(AXIS), P()), out_specs=P(),
        check_vma=False))
    zeros = jax.jit(lambda p: (jnp.zeros((), jnp.float32),
                               jax.tree_util.tree_map(jnp.zeros_like, p)),
                    out_shardings=replicated(mesh))
    finish = jax.jit(lambda acc: jax.tree_util.tree_map(lambda x: x / batch_size, acc))

    def value_and_grad(params, key, data):
        # Host values (numpy) enter as replicated inputs on every process.
        key_data = np.asarray(jax.random.key_data(key))
        acc = zeros(params)
        for start in range(0, per_device, step):
            acc = call(acc, params, key_data, data, np.int32(start))
        return finish(acc)

    return value_and_grad


__all__ = [
    "AXIS",
    "initialize",
    "make_mesh",
    "make_value_and_grad",
    "map_tasks",
    "chunked_task_map",
    "TASK_MAPS",
    "resolve_layout",
    "replicate",
    "to_host",
    "strata_rows",
    "shard_slots",
    "local_slot_range",
]
