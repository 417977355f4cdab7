"""The Houses MDP and its NAV / PICK tasks.

State s = held * (4 H W) + pose, pose = (y * W + x) * 4 + o (o: N, E, S, W), and
held in 0..K: 0 for empty hands, k for the k-th pickable category
(`classes.PICKABLE[k - 1]`). Actions: forward, turn-left, turn-right (the core's
`oriented_grid_mdp`, in every held layer), pick (facing a pickable object with empty
hands: hold its category; otherwise nothing) and drop (empty the hands). Picked
objects stay drawn where they were: the state, not the picture, records what is
held. The dynamics depend only on the house, so every task in a house shares them
and the goal lives only in the reward.

Tasks and their true reward (1 at success states, 0 elsewhere; never terminal):
  NAV room r:        the agent stands in a cell of room r (any heading, any hands).
  NAV object c:      the agent stands next to (4-neighbour) an object of class c.
  PICK c to room r:  the agent holds category c and stands in room r.
The expert is the MaxEnt-optimal policy under EXPERT_SCALE x the true reward,
gamma = 0.99, T = 40; at the goal it keeps the reward by turning in place.
Object tasks aim at an object with a distractor of a similar category in the house
(`classes.ObjectClass.group`), and rooms repeat types, so the demos must say which.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jmandril import mdp as mdp_lib
from jmandril import planning
from jmandril.envs.houses import classes as C
from jmandril.envs.houses.layout import House
from jmandril.envs.houses.render import HEADINGS

HORIZON = 40
DISCOUNT = 0.99
EXPERT_SCALE = 10.0  # makes the MaxEnt expert near-optimal (>= 95% success)
NUM_HELD = len(C.PICKABLE) + 1
FORWARD, LEFT, RIGHT, PICK, DROP = range(5)
NAV_ROOM, NAV_OBJECT, PICK_TO_ROOM = range(3)
KIND_NAMES = ("nav-room", "nav-object", "pick")


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """kind: NAV_ROOM / NAV_OBJECT / PICK_TO_ROOM; room: room index or -1; obj: the
    object class (NAV_OBJECT, PICK_TO_ROOM) or -1."""

    kind: int
    room: int = -1
    obj: int = -1


def num_states(house: House) -> int:
    height, width = house.shape
    return NUM_HELD * 4 * height * width


def next_state_table(house: House) -> np.ndarray:
    """[S, 5] int32 next states of forward, left, right, pick and drop."""
    height, width = house.shape
    poses = 4 * height * width
    moves = np.asarray(mdp_lib.oriented_grid_mdp(house.free, horizon=1).next_state)
    pose = np.arange(poses)
    cell, o = np.divmod(pose, 4)
    y, x = np.divmod(cell, width)
    dy, dx = np.array(HEADINGS).T
    fy = np.clip(y + dy[o], 0, height - 1)
    fx = np.clip(x + dx[o], 0, width - 1)
    faced = house.cls[fy, fx].astype(np.int64) - C.OBJECT_BASE  # object index or < 0
    held_of = np.zeros(256, np.int64)
    for k, j in enumerate(C.PICKABLE):
        held_of[j] = k + 1
    pick_to = np.where(faced >= 0, held_of[np.maximum(faced, 0)], 0)  # 0: not pickable
    table = np.zeros((NUM_HELD * poses, 5), np.int64)
    for held in range(NUM_HELD):
        base = held * poses
        table[base:base + poses, :3] = base + moves
        table[base:base + poses, PICK] = np.where(
            (held == 0) & (pick_to > 0), pick_to * poses + pose, base + pose)
        table[base:base + poses, DROP] = pose
    return table.astype(np.int32)


def success_states(house: House, spec: TaskSpec) -> np.ndarray:
    """[S] bool: where the task's true reward is 1."""
    height, width = house.shape
    cells = np.zeros((height, width), bool)
    if spec.kind in (NAV_ROOM, PICK_TO_ROOM):
        cells = (house.room == spec.room) & house.free
    else:
        target = house.cls == spec.obj
        near = np.zeros_like(target)
        near[1:] |= target[:-1]
        near[:-1] |= target[1:]
        near[:, 1:] |= target[:, :-1]
        near[:, :-1] |= target[:, 1:]
        cells = near & house.free
    pose_ok = np.repeat(cells.ravel(), 4)
    held_ok = np.ones(NUM_HELD, bool)
    if spec.kind == PICK_TO_ROOM:
        held_ok[:] = False
        held_ok[C.PICKABLE.index(spec.obj - C.OBJECT_BASE) + 1] = True
    return (held_ok[:, None] & pose_ok[None]).ravel()


def house_mdp(house: House, init: np.ndarray | None = None, *,
              table: np.ndarray | None = None) -> mdp_lib.TabularMDP:
    """The house's MDP, gamma = 0.99, T = 40 (init: uniform over free empty-hand poses);
    `table`: its `next_state_table`, if already built."""
    table = next_state_table(house) if table is None else table
    if init is None:
        init = np.zeros(table.shape[0])
        poses = np.repeat(house.free.ravel(), 4)
        init[:poses.size] = poses / poses.sum()
    return mdp_lib.TabularMDP.from_next_states(table, init, HORIZON, DISCOUNT,
                                               dtype=jnp.float32)


def uniform_start(house: House, success: np.ndarray) -> np.ndarray:
    """[S] the start distribution: uniform over the free poses, empty-handed, off the
    goal. Starts spread over the whole house, so that 5 demos show a small part of it."""
    height, width = house.shape
    d = np.zeros(success.shape[0])
    poses = 4 * height * width
    d[:poses] = np.repeat(house.free.ravel(), 4) & ~success[:poses]
    return d / d.sum()


@jax.jit
def _expert(mdp, success):
    reward = EXPERT_SCALE * success.astype(jnp.float32)
    _, log_pi = planning.soft_value_iteration(mdp, reward)
    d = planning.state_visitations(mdp, log_pi)
    return log_pi, jnp.sum(d[-2] * reward) / EXPERT_SCALE


def expert(mdp: mdp_lib.TabularMDP, success: np.ndarray):
    """The expert's log-policy [T, S, A] and its success rate (`success_rate`)."""
    log_pi, rate = _expert(mdp, jnp.asarray(success))
    return log_pi, float(rate)


def success_rate(mdp: mdp_lib.TabularMDP, success, log_policy) -> jax.Array:
    """P(s_{T-1} in success) of a policy [T, S, A] from the MDP's start distribution, a
    scalar in [0, 1] (jittable); success [S].

    s_{T-1} is the last state that collects reward: the last action (into s_T) changes
    no return, so a MaxEnt policy takes it uniformly and s_T is not a fair test.
    """
    d = planning.state_visitations(mdp, log_policy)
    p = jnp.sum(d[-2] * jnp.asarray(success, d.dtype))
    return jnp.clip(p, 0.0, 1.0)  # float32 rounding can put the sum a few ulp past 1


def pickable_in(house: House) -> list[int]:
    """The classes of the pickable objects in the house."""
    objects = np.unique(house.cls[house.cls >= C.OBJECT_BASE])
    return [int(c) for c in objects if (c - C.OBJECT_BASE) in C.PICKABLE]


def _with_distractor(house: House, candidates: list[int]) -> list[int]:
    """The candidate classes with another class of the same group in the house (all of
    them if none has one)."""
    present = {int(c) for c in np.unique(house.cls[house.cls >= C.OBJECT_BASE])}
    group = lambda c: C.OBJECTS[c - C.OBJECT_BASE].group  # noqa: E731
    paired = [c for c in candidates if any(group(o) == group(c) for o in present - {c})]
    return paired or candidates


def sample_task(rng: np.random.Generator, house: House, pick: bool | None = None) -> TaskSpec:
    """Draws a task whose target exists in the house: PICK if `pick`, NAV (to a room
    or an object, evenly) if not, any of the three kinds if None. Object targets have a
    distractor of their group where the house has one."""
    objects = [int(c) for c in np.unique(house.cls[house.cls >= C.OBJECT_BASE])]
    pickable = pickable_in(house)
    if pick is None:
        kind = int(rng.integers(3))
    else:
        kind = PICK_TO_ROOM if pick else int(rng.integers(2))
    if kind == PICK_TO_ROOM:
        if not pickable:
            raise ValueError("this house has no pickable object for a PICK task.")
        obj = int(rng.choice(_with_distractor(house, pickable)))
        home = {int(house.room[y, x]) for y, x in zip(*np.nonzero(house.cls == obj),
                                                       strict=True)}
        rooms = [r for r in range(len(house.room_types)) if r not in home] or [0]
        return TaskSpec(PICK_TO_ROOM, room=int(rng.choice(rooms)), obj=obj)
    if kind == NAV_OBJECT and objects:
        return TaskSpec(NAV_OBJECT, obj=int(rng.choice(_with_distractor(house, objects))))
    return TaskSpec(NAV_ROOM, room=int(rng.integers(len(house.room_types))))


def describe(house: House, spec: TaskSpec) -> str:
    """A one-line instruction, e.g. 'pick up the laptop and bring it to the kitchen'."""
    room = lambda r: C.ROOM_TYPES[house.room_types[r]].replace("_", " ")  # noqa: E731
    if spec.kind == NAV_ROOM:
        return f"go to the {room(spec.room)}"
    name = C.NAMES[spec.obj].replace("_", " ")
    if spec.kind == NAV_OBJECT:
        return f"go to the {name}"
    return f"pick up the {name} and bring it to the {room(spec.room)}"


def sample_demos(key: jax.Array, mdp, log_policy, num: int):
    """num expert demos: states [N, T+1], actions [N, T]."""
    return _sample(key, mdp, log_policy, num)


_sample = jax.jit(planning.sample_trajectories, static_argnums=3)


MIN_EXPERT_SUCCESS = 0.9  # draws whose goal is too far for T = 40 are redrawn


@dataclasses.dataclass(frozen=True)
class Environment:
    """One environment: a task in a house from spread-out starts.

    Attributes:
      spec: the task.
      init: [S] the start distribution (`uniform_start`).
      success: [S] bool, where the true reward is 1.
      log_policy: [T, S, A] the expert's policy.
      expert_success: its success rate (`success_rate`).
    """

    spec: TaskSpec
    init: np.ndarray
    success: np.ndarray
    log_policy: jax.Array
    expert_success: float


def draw_environment(rng: np.random.Generator, house: House, *, tries: int = 50,
                     pick: bool | None = None, table: np.ndarray | None = None
                     ) -> Environment:
    """Draws a task (`sample_task`) until the expert succeeds with >= MIN_EXPERT_SUCCESS
    from the spread-out starts (`table`: the house's `next_state_table`, if built)."""
    table = next_state_table(house) if table is None else table
    for _ in range(tries):
        spec = sample_task(rng, house, pick)
        success = success_states(house, spec)
        init = uniform_start(house, success)
        log_pi, rate = expert(house_mdp(house, init, table=table), success)
        if rate >= MIN_EXPERT_SUCCESS:
            return Environment(spec, init, success, log_pi, rate)
    raise RuntimeError(f"no task with an expert success >= {MIN_EXPERT_SUCCESS} in {tries} "
                       "draws; the house may be too large for T = 40.")
