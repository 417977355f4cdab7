"""MDPs from the ecosystem, and demonstrations in the formats people have.

  from_toy_text(env, horizon)   gymnasium's toy-text environments (FrozenLake,
                                CliffWalking, Taxi: anything exposing `P`), exactly
  from_minigrid(env, horizon)   a MiniGrid environment with a fixed layout, by
                                enumerating the agent's (cell, direction) states
  demo_states(g, trajectories)  gymnasium rollouts or imitation `Trajectory`s ->
                                states [N, T+1], actions [N, T] for the IRL loss
  to_trajectories(g, states, actions)   and back, in imitation's layout
  policy(g, reward)             a learned reward's MaxEnt (or optimal) policy, with
                                `predict(obs)` as stable-baselines3 has it
  g.current_state(env)          the state an environment is in now (MiniGrid's agent
                                pose, toy-text's `s`): obs_to_state for dict observations

An episode's end is a state property here: a state entered by a terminating
transition is terminal and absorbing (every action stays, reward 0), so that a
finite-horizon MaxEnt planner sees episodes of any length as T steps. A caution for soft
planning: every action of an absorbing state is allowed, so soft value iteration credits
it log|A| per remaining step, as it does any other state; two terminal states of equal
reward (FrozenLake's hole and its goal once entered) then have equal soft values, and a
soft expert is not pushed away from a hole by anything but the reward it gives. Give the
terminal states a reward of their own (e.g. a negative one for holes) where that
matters, or build the MDP with `terminal_actions="one"`: a terminal state then allows
action 0 alone, so its soft value is its reward and nothing more (every live state
still earns up to log|A| a step, so a soft expert then also puts off entering the goal).
The hard planner is unaffected either way. Rewards are [S, A] (the expected reward of
each action, e.g. entering the goal); a reward net's [S] output is a state reward. The
MDP and its reward are float32 unless `dtype` says otherwise. gymnasium and
minigrid are an optional extra (`pip install 'jmandril[gym]'`), imported only when a
function needs them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np

from jmandril import mdp as mdp_lib
from jmandril.io import require


class TrajectoryError(ValueError):
    """A trajectory that is not a demonstration of the MDP; the message names the step."""


@dataclasses.dataclass(frozen=True)
class GymMDP:
    """An ecosystem environment as a tabular MDP.

    Attributes:
      mdp: the TabularMDP (toy-text: stochastic [S, A, S]; MiniGrid: deterministic
        [S, A] next states), terminal states absorbing.
      reward: [S, A] float in the MDP's dtype, the environment's expected reward per
        action (MiniGrid: 1 for stepping onto the goal, without its time discount).
      terminal: [S] bool, where an episode ends.
      inputs: [S, ...] what a reward net reads per state: a one-hot [S] (toy-text), or
        the fully observable grid encoding [W, H, 3] with the agent drawn in it, as
        MiniGrid's `FullyObsWrapper` gives it.
      poses: MiniGrid: [S, 3] int (x, y, direction) of each state; None for toy-text,
        whose states are the environment's own integers.
      name: the environment's id.
    """

    mdp: mdp_lib.TabularMDP
    reward: np.ndarray
    terminal: np.ndarray
    inputs: np.ndarray
    poses: np.ndarray | None = None
    name: str = ""

    @property
    def num_states(self) -> int:
        return self.mdp.num_states

    def current_state(self, env: Any) -> int:
        """The state `env` (an environment of this MDP, wrapped or not) is in now:
        MiniGrid's agent pose (`agent_pos`, `agent_dir`) or toy-text's `s`. Pass
        `lambda obs: g.current_state(env)` as obs_to_state where observations (MiniGrid's
        dicts) do not name the state."""
        base = getattr(env, "unwrapped", env)
        if self.poses is not None:
            if not (hasattr(base, "agent_pos") and hasattr(base, "agent_dir")):
                raise TypeError(f"{type(base).__name__} has no agent_pos / agent_dir: not a "
                                f"MiniGrid environment like {self.name}.")
            return self.state_of(*map(int, base.agent_pos), int(base.agent_dir))
        if not hasattr(base, "s"):
            raise TypeError(f"{type(base).__name__} has no current state `s`: not a "
                            f"toy-text environment like {self.name}.")
        state = int(base.s)
        if not 0 <= state < self.num_states:
            raise TrajectoryError(f"{self.name} is in state {state}, outside its "
                                  f"{self.num_states} states.")
        return state

    def state_of(self, x: int, y: int, direction: int) -> int:
        """MiniGrid: the state of the agent at cell (x, y) facing `direction`."""
        if self.poses is None:
            raise TypeError(f"{self.name} has no poses: its states are its own integers.")
        hit = np.flatnonzero((self.poses == (x, y, direction)).all(1))
        if not hit.size:
            raise TrajectoryError(f"({x}, {y}) facing {direction} is not a state of "
                                  f"{self.name} (a wall, an object, or off the grid).")
        return int(hit[0])


def _make(env: Any, **kwargs):
    if isinstance(env, str):
        gymnasium = require("gymnasium", "gym")
        if env.startswith("MiniGrid"):
            require("minigrid", "gym")  # registers the MiniGrid ids
        return gymnasium.make(env, **kwargs)
    if kwargs:
        raise TypeError("keyword arguments are for an environment given by its id.")
    if not hasattr(env, "unwrapped"):
        raise TypeError(f"env must be a gymnasium environment or its id (a str), got a "
                        f"{type(env).__name__}.")
    return env


def _env_name(env) -> str:
    spec = getattr(env, "spec", None)
    return getattr(spec, "id", None) or type(getattr(env, "unwrapped", env)).__name__


TERMINAL_ACTIONS = ("all", "one")


def _terminal_mask(terminal: np.ndarray, num_actions: int, terminal_actions: str):
    """The action mask [S, A] that leaves a terminal state action 0 alone ("one"), or
    None (every action allowed everywhere: "all")."""
    if terminal_actions not in TERMINAL_ACTIONS:
        raise ValueError(f"terminal_actions must be one of {TERMINAL_ACTIONS}, got "
                         f"{terminal_actions!r}.")
    if terminal_actions == "all":
        return None
    mask = np.ones((terminal.size, num_actions), bool)
    mask[terminal, 1:] = False
    return mask


def from_toy_text(env: Any, horizon: int, discount: float = 1.0, *, dtype=None,
                  terminal_actions: str = "all", **make_kwargs) -> GymMDP:
    """A gymnasium environment with a transition table `P` as a TabularMDP.

    Args:
      env: an environment or its id ("FrozenLake-v1", "CliffWalking-v1", "Taxi-v4");
        `make_kwargs` go to gymnasium.make (e.g. is_slippery=False).
      horizon: T, the number of steps a demo takes.
      discount: gamma.
      terminal_actions: "all" (a terminal state allows every action, each staying) or
        "one" (action 0 alone: no entropy credited there by soft planning).

    Returns:
      The MDP with P's probabilities summed per next state (slippery moves kept
      exactly), the environment's start distribution, and its terminal states absorbing.
    """
    _terminal_mask(np.zeros(0, bool), 1, terminal_actions)  # checked before any work
    env = _make(env, **make_kwargs)
    name, base = _env_name(env), env.unwrapped
    table = getattr(base, "P", None)
    if not isinstance(table, Mapping):
        raise ValueError(f"{name} has no transition table `P`; from_toy_text takes "
                         "gymnasium's toy-text environments (FrozenLake, CliffWalking, Taxi).")
    S, A = int(base.observation_space.n), int(base.action_space.n)
    init = getattr(base, "initial_state_distrib", None)
    if init is None:
        raise ValueError(f"{name} has no `initial_state_distrib`: its start distribution "
                         "cannot be read exactly.")
    P = np.zeros((S, A, S))
    R = np.zeros((S, A))
    ends = np.zeros(S, bool)
    for s in range(S):
        for a in range(A):
            for p, s2, r, done in table[s][a]:
                P[s, a, s2] += p
                R[s, a] += p * r
                ends[s2] |= bool(done and p > 0)
    # An episode ends on entering a terminal state, from wherever it can be reached: a
    # state also entered without ending it, on the way from a start, has no tabular
    # form. (Moves out of terminal states, like Taxi's after a drop-off, never run.)
    reach = np.asarray(init) > 0
    while True:
        grown = reach | (P[reach & ~ends].sum((0, 1)) > 0)
        if (grown == reach).all():
            break
        reach = grown
    enters = np.zeros(S, bool)
    for s in np.flatnonzero(reach & ~ends):
        for a in range(A):
            for p, s2, _, done in table[s][a]:
                enters[s2] |= bool(p > 0 and not done)
    mixed = ends & enters
    if mixed.any():
        raise ValueError(f"{name}: states {np.flatnonzero(mixed)[:5].tolist()} are entered "
                         "both ending and not ending the episode; termination is not a "
                         "property of the state, so no tabular MDP here can keep it.")
    P[ends] = 0.0
    P[np.flatnonzero(ends), :, np.flatnonzero(ends)] = 1.0  # P[e, :, e] = 1
    R[ends] = 0.0
    mdp = mdp_lib.TabularMDP.from_transitions(
        P, np.asarray(init, np.float64), horizon, discount, dtype=dtype,
        action_mask=_terminal_mask(ends, A, terminal_actions))
    return GymMDP(mdp=mdp, reward=R.astype(mdp.init.dtype), terminal=ends,
                  inputs=np.eye(S, dtype=np.float32), name=name)


# MiniGrid's actions that move the agent and change nothing else.
MINIGRID_ACTIONS = ("left", "right", "forward")


def from_minigrid(env: Any, horizon: int, discount: float = 1.0, *, seed: int = 0,
                  init: str = "reset", dtype=None, terminal_actions: str = "all",
                  **make_kwargs) -> GymMDP:
    """A MiniGrid environment's layout (after reset(seed=seed)) as a TabularMDP.

    The states are the agent's (cell, direction) on every cell it can stand on; the
    actions are left, right and forward (pickup, drop and toggle change the layout, so
    a fixed-layout MDP leaves them out). Stepping onto a goal or lava ends the episode:
    those states absorb.

    Args:
      env: an environment or its id ("MiniGrid-Empty-5x5-v0", ...).
      init: "reset" (the agent's start pose) or "uniform" (every non-terminal pose).
      terminal_actions: as `from_toy_text`'s ("one": a goal or lava pose allows left
        alone, action 0).
    """
    if init not in ("reset", "uniform"):
        raise ValueError(f"init must be 'reset' or 'uniform', got {init!r}.")
    _terminal_mask(np.zeros(0, bool), 1, terminal_actions)
    env = _make(env, **make_kwargs)
    name, base = _env_name(env), env.unwrapped
    if not all(hasattr(base, k) for k in ("grid", "agent_pos", "agent_dir", "actions")):
        raise ValueError(f"{name} is not a MiniGrid environment (no grid and agent pose).")
    from minigrid.core.constants import COLOR_TO_IDX, DIR_TO_VEC, OBJECT_TO_IDX

    base.reset(seed=seed)
    grid = base.grid
    W, H = grid.width, grid.height

    def standable(x, y):
        cell = grid.get(x, y)
        return cell is None or cell.can_overlap()

    cells = [(x, y) for y in range(H) for x in range(W) if standable(x, y)]
    poses = np.array([(x, y, d) for x, y in cells for d in range(4)], np.int64)
    index = {tuple(p): i for i, p in enumerate(poses.tolist())}
    S, A = len(poses), len(MINIGRID_ACTIONS)
    nxt = np.zeros((S, A), np.int64)
    R = np.zeros((S, A))
    kind = lambda x, y: getattr(grid.get(x, y), "type", None)  # noqa: E731
    terminal = np.array([kind(x, y) in ("goal", "lava") for x, y, _ in poses])
    for i, (x, y, d) in enumerate(poses.tolist()):
        if terminal[i]:
            nxt[i] = i
            continue
        nxt[i, 0] = index[x, y, (d - 1) % 4]
        nxt[i, 1] = index[x, y, (d + 1) % 4]
        fx, fy = x + int(DIR_TO_VEC[d][0]), y + int(DIR_TO_VEC[d][1])
        ahead = 0 <= fx < W and 0 <= fy < H and standable(fx, fy)
        nxt[i, 2] = index[fx, fy, d] if ahead else i
        R[i, 2] = float(ahead and kind(fx, fy) == "goal")
    if init == "reset":
        start = np.zeros(S)
        start[index[(*map(int, base.agent_pos), int(base.agent_dir))]] = 1.0
    else:
        start = (~terminal).astype(np.float64) / (~terminal).sum()
    encoded = grid.encode()  # [W, H, 3]
    inputs = np.repeat(encoded[None], S, 0)
    inputs[np.arange(S), poses[:, 0], poses[:, 1]] = np.stack(
        [np.full(S, OBJECT_TO_IDX["agent"]), np.full(S, COLOR_TO_IDX["red"]), poses[:, 2]], 1)
    mdp = mdp_lib.TabularMDP.from_next_states(
        nxt, start, horizon, discount, dtype=dtype or jnp.float32,
        action_mask=_terminal_mask(terminal, A, terminal_actions))
    return GymMDP(mdp=mdp, reward=R.astype(mdp.init.dtype), terminal=terminal,
                  inputs=inputs.astype(np.uint8), poses=poses, name=name)


# ---- Demonstrations -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """imitation's `Trajectory` layout, duck-typed (no torch needed): obs [L+1] states,
    acts [L], infos (None or [L] dicts), terminal (whether it ended the episode)."""

    obs: np.ndarray
    acts: np.ndarray
    infos: Any = None
    terminal: bool = True


def _parts(traj) -> tuple[Any, Any]:
    if hasattr(traj, "obs") and hasattr(traj, "acts"):
        return traj.obs, traj.acts
    if isinstance(traj, Mapping):
        for o, a in (("obs", "acts"), ("observations", "actions")):
            if o in traj and a in traj:
                return traj[o], traj[a]
        raise TrajectoryError(f"a trajectory dict needs 'obs' and 'acts' (or 'observations' "
                              f"and 'actions'), got keys {sorted(traj)}.")
    if isinstance(traj, tuple | list) and len(traj) == 2:
        return traj
    raise TrajectoryError(f"a trajectory is an object with .obs and .acts, a dict, or an "
                          f"(obs, acts) pair; got {type(traj).__name__}.")


def _default_state(g: GymMDP) -> Callable[[Any], int]:
    def state(o):
        if g.poses is not None and np.ndim(o) == 1 and np.size(o) == 3:
            return g.state_of(*map(int, o))  # a MiniGrid (x, y, direction)
        if isinstance(o, Mapping) and g.poses is not None:
            raise TrajectoryError(
                f"a MiniGrid observation dict (keys {sorted(o)}) holds no agent pose; record "
                "(*env.unwrapped.agent_pos, env.unwrapped.agent_dir) at each step and pass "
                "those triples as obs, or pass obs_to_state.")
        if not isinstance(o, Mapping) and np.ndim(o) == 0 and np.issubdtype(
                np.asarray(o).dtype, np.integer):
            return int(o)
        shown = repr(o if isinstance(o, Mapping) else np.asarray(o).tolist())
        shown = shown if len(shown) <= 80 else shown[:77] + "..."
        raise TrajectoryError(f"observation {shown} is not a state index; pass obs_to_state "
                              "to map observations to states.")
    return state


def demo_states(g: GymMDP, trajectories: Iterable, *,
                obs_to_state: Callable[[Any], int] | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Demonstrations [N, T+1] states and [N, T] actions, the IRL loss's input.

    Args:
      g: the MDP the trajectories come from.
      trajectories: imitation `Trajectory`s (anything with .obs and .acts), dicts with
        "obs"/"acts" (or "observations"/"actions"), or (obs, acts) pairs from gymnasium
        rollouts: obs has one more entry than acts. Observations are state indices
        (toy-text), MiniGrid (x, y, direction) triples, or anything `obs_to_state` maps.

    A trajectory shorter than T must end in a terminal state, and is padded there (the
    state absorbs; the padded actions are 0). Raises TrajectoryError naming the
    trajectory and step of the first problem: a state out of range, an action the MDP
    does not have, a move the dynamics cannot make, or a length beyond the horizon.
    """
    state = obs_to_state or _default_state(g)
    T, S, A = g.mdp.horizon, g.num_states, g.mdp.num_actions
    prob = _probabilities(g)
    mask = None if g.mdp.action_mask is None else np.asarray(g.mdp.action_mask)
    all_states, all_actions = [], []
    for n, traj in enumerate(trajectories):
        obs, acts = _parts(traj)
        acts = np.asarray(acts)
        where = f"trajectory {n}"
        if acts.ndim != 1 or len(obs) != acts.size + 1:
            raise TrajectoryError(f"{where}: obs must hold one more entry than acts, got "
                                  f"{len(obs)} observations and {acts.size} actions.")
        if acts.size > T:
            raise TrajectoryError(f"{where} has {acts.size} actions, beyond the horizon T = {T}.")
        try:
            states = [state(o) for o in obs]
        except TrajectoryError as err:
            raise TrajectoryError(f"{where}: {err}") from None
        for t, s in enumerate(states):
            if not 0 <= s < S:
                raise TrajectoryError(f"{where}, step {t}: state {s} is not in [0, {S}).")
        for t, a in enumerate(acts.tolist()):
            if not (isinstance(a, int) and 0 <= a < A):
                raise TrajectoryError(f"{where}, step {t}: action {a!r} is not an action of "
                                      f"{g.name} (0 .. {A - 1}).")
            if mask is not None and not mask[states[t], a]:
                raise TrajectoryError(f"{where}, step {t}: action {a} is not allowed in "
                                      f"terminal state {states[t]} of {g.name} (built with "
                                      "terminal_actions='one': action 0 alone).")
            if prob(states[t], a, states[t + 1]) <= 0:
                raise TrajectoryError(f"{where}, step {t}: action {a} cannot take state "
                                      f"{states[t]} to state {states[t + 1]} in {g.name}.")
        if acts.size < T and not g.terminal[states[-1]]:
            raise TrajectoryError(f"{where} ends after {acts.size} of T = {T} steps in state "
                                  f"{states[-1]}, which is not terminal; a demo runs for the "
                                  "horizon or ends the episode.")
        pad = T - acts.size
        all_states.append(states + [states[-1]] * pad)
        all_actions.append(acts.tolist() + [0] * pad)
    if not all_states:
        raise TrajectoryError("no trajectories given.")
    return np.asarray(all_states, np.int32), np.asarray(all_actions, np.int32)


def _probabilities(g: GymMDP) -> Callable[[int, int, int], float]:
    if g.mdp.next_state is not None:
        table = np.asarray(g.mdp.next_state)
        return lambda s, a, s2: float(table[s, a] == s2)
    P = np.asarray(g.mdp.transition)
    return lambda s, a, s2: float(P[s, a, s2])


def to_trajectories(g: GymMDP, states: np.ndarray, actions: np.ndarray) -> list[Trajectory]:
    """Demos [N, T+1] / [N, T] back into imitation-layout Trajectories (obs: state
    indices), each cut where it first enters a terminal state (the rest is padding)."""
    states, actions = np.asarray(states), np.asarray(actions)
    T = g.mdp.horizon
    if states.ndim != 2 or states.shape[1] != T + 1 or actions.shape != (states.shape[0], T):
        raise TrajectoryError(f"states must be [N, T+1] and actions [N, T] with T = {T}, got "
                              f"{states.shape} and {actions.shape}.")
    for name, x in (("states", states), ("actions", actions)):
        if not np.issubdtype(x.dtype, np.integer):
            raise TrajectoryError(f"{name} must hold integers, got dtype {x.dtype}.")
    bad = np.argwhere((states < 0) | (states >= g.num_states))
    if bad.size:
        n, t = bad[0]
        raise TrajectoryError(f"demo {n}, step {t}: state {states[n, t]} is not in "
                              f"[0, {g.num_states}).")
    A = g.mdp.num_actions
    bad = np.argwhere((actions < 0) | (actions >= A))
    if bad.size:
        n, t = bad[0]
        raise TrajectoryError(f"demo {n}, step {t}: action {actions[n, t]} is not an action "
                              f"of {g.name} (0 .. {A - 1}).")
    out = []
    for s, a in zip(states, actions, strict=True):
        hit = np.flatnonzero(g.terminal[s])
        end = int(hit[0]) if hit.size else T
        out.append(Trajectory(obs=s[:end + 1].copy(), acts=a[:end].copy(),
                              terminal=bool(hit.size)))
    return out


class TabularPolicy:
    """A finite-horizon policy over an MDP's states, for gymnasium rollouts.

    `predict` follows stable-baselines3's: predict(obs, state=None, episode_start=None,
    deterministic=False) -> (action, state), where the policy's `state` is the time step
    (a time-varying policy, like the planners'); pass back the returned state at each
    step, None (or episode_start True) at an episode's first. After T steps the last
    step's policy (t = T-1) goes on being used.

    Attributes:
      log_policy: [T, S, A] log pi_t(a | s).
      obs_to_state: obs -> state index (default: the observation is the state, or a
        MiniGrid (x, y, direction) triple; see `GymMDP.current_state` for dicts).
    """

    def __init__(self, log_policy, obs_to_state: Callable[[Any], int], seed: int = 0):
        self.log_policy = np.asarray(log_policy, np.float64)
        if self.log_policy.ndim != 3:
            raise ValueError(f"log_policy must be [T, S, A], got shape {self.log_policy.shape}.")
        self.obs_to_state = obs_to_state
        self._rng = np.random.default_rng(seed)

    def probabilities(self, state: int, t: int = 0) -> np.ndarray:
        """pi_t(. | state), [A] (t past the horizon: its last step)."""
        T, S, _ = self.log_policy.shape
        if not 0 <= state < S:
            raise ValueError(f"state {state} is not one of this policy's {S} states.")
        if t < 0:
            raise ValueError(f"the time step must be >= 0, got {t}.")
        p = np.exp(self.log_policy[min(t, T - 1), state])
        return p / p.sum()

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = False):
        """The action for `obs` at time step `state` (None: 0) and the next step."""
        t = 0 if state is None or (episode_start is not None and np.all(episode_start)) \
            else int(np.asarray(state).reshape(-1)[0])
        s = self.obs_to_state(obs)
        if not 0 <= s < self.log_policy.shape[1]:
            raise ValueError(f"obs {obs!r} is state {s}, not one of this policy's "
                             f"{self.log_policy.shape[1]} states.")
        p = self.probabilities(s, t)
        action = int(np.argmax(p)) if deterministic else int(self._rng.choice(p.size, p=p))
        return action, t + 1


def policy(g: GymMDP, reward, *, soft: bool = True,
           obs_to_state: Callable[[Any], int] | None = None, seed: int = 0) -> TabularPolicy:
    """The MaxEnt policy of `reward` ([S] or [S, A], e.g. `prior.adapt`'s) in g's MDP
    (soft value iteration; `soft=False`: the hard-optimal policy), as a TabularPolicy
    whose sampling is seeded by `seed`."""
    import jax

    from jmandril import planning

    r = np.asarray(reward)
    S, A = g.num_states, g.mdp.num_actions
    if r.shape not in ((S,), (S, A)):
        raise ValueError(f"reward must be [S = {S}] or [S, A = {S}, {A}], got shape {r.shape}.")
    if not np.isfinite(r).all():
        raise ValueError("reward holds a non-finite value; it has no policy.")
    planner = planning.soft_value_iteration if soft else planning.hard_value_iteration
    _, log_pi = jax.jit(planner)(g.mdp, jnp.asarray(r, g.reward.dtype))
    return TabularPolicy(log_pi, obs_to_state or _default_state(g), seed)
