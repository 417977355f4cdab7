"""Finite-horizon tabular MDPs as pytrees.

Letters used in shapes throughout jmandril:
  S: number of states.
  A: number of actions.
  T: horizon, the number of decisions in an episode; a trajectory has T + 1 states.
  B: number of tasks in a batch (only ever added by `jax.vmap` at a call site).
  N: number of demonstrations.

An MDP carries either a deterministic next-state table (`next_state`, [S, A]) or a
stochastic transition tensor (`transition`, [S, A, S]), never both. The horizon and
the discount are static (part of the pytree structure, not leaves), so a change of
either recompiles, and tasks in one `vmap` must share them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

_ATOL = 1e-5  # tolerance on probability sums: float32 tables sum to 1 within ~1e-7 * S


@struct.dataclass
class TabularMDP:
    """A finite-horizon tabular MDP.

    Attributes:
      init: [S] float, the initial-state distribution.
      next_state: [S, A] int32 next-state table (deterministic dynamics) or None.
      transition: [S, A, S] float probabilities P(s' | s, a) (stochastic) or None.
      action_mask: [S, A] bool, True where an action is allowed, or None (all are).
      horizon: static int T >= 1.
      discount: static float gamma in [0, 1].
    """

    init: jax.Array  # [S] float
    next_state: jax.Array | None = None  # [S, A] int32
    transition: jax.Array | None = None  # [S, A, S] float
    action_mask: jax.Array | None = None  # [S, A] bool
    horizon: int = struct.field(pytree_node=False, default=1)
    discount: float = struct.field(pytree_node=False, default=1.0)

    @property
    def num_states(self) -> int:
        return self.init.shape[-1]

    @property
    def num_actions(self) -> int:
        if self.next_state is not None:
            return self.next_state.shape[-1]
        return self.transition.shape[-2]

    @property
    def is_deterministic(self) -> bool:
        return self.next_state is not None

    @classmethod
    def from_transitions(
        cls,
        transition: jax.typing.ArrayLike,
        init: jax.typing.ArrayLike,
        horizon: int,
        discount: float = 1.0,
        *,
        action_mask: jax.typing.ArrayLike | None = None,
        dtype: jnp.dtype | None = None,
    ) -> TabularMDP:
        """Builds a stochastic MDP from P [S, A, S] and init [S], validating both."""
        dtype = dtype or jnp.result_type(float)
        mdp = cls(
            init=jnp.asarray(init, dtype),
            transition=jnp.asarray(transition, dtype),
            action_mask=None if action_mask is None else jnp.asarray(action_mask, bool),
            horizon=horizon,
            discount=discount,
        )
        validate(mdp, raw_init=init, raw_table=transition)
        return mdp

    @classmethod
    def from_next_states(
        cls,
        next_state: jax.typing.ArrayLike,
        init: jax.typing.ArrayLike,
        horizon: int,
        discount: float = 1.0,
        *,
        action_mask: jax.typing.ArrayLike | None = None,
        dtype: jnp.dtype | None = None,
    ) -> TabularMDP:
        """Builds a deterministic MDP from a next-state table [S, A] and init [S]."""
        dtype = dtype or jnp.result_type(float)
        raw = np.asarray(next_state) if not isinstance(next_state, jax.core.Tracer) else None
        if raw is not None and raw.size and not np.issubdtype(raw.dtype, np.integer):
            raise ValueError(f"next_state must hold integer state indices, got dtype {raw.dtype}.")
        mdp = cls(
            init=jnp.asarray(init, dtype),
            next_state=jnp.asarray(next_state, jnp.int32),
            action_mask=None if action_mask is None else jnp.asarray(action_mask, bool),
            horizon=horizon,
            discount=discount,
        )
        validate(mdp, raw_init=init, raw_table=next_state)
        return mdp

    def with_init(self, init: jax.typing.ArrayLike) -> TabularMDP:
        """Returns a copy with another initial-state distribution [S] (validated)."""
        mdp = self.replace(init=jnp.asarray(init, self.init.dtype))
        validate(mdp, raw_init=init)
        return mdp

    def transition_matrix(self) -> jax.Array:
        """Returns the dense [S, A, S] transition tensor (for tests and small MDPs)."""
        if self.transition is not None:
            return self.transition
        return jax.nn.one_hot(self.next_state, self.num_states, dtype=self.init.dtype)


def _concrete(x) -> np.ndarray | None:
    if x is None or isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


def validate(mdp: TabularMDP, *, raw_init=None, raw_table=None) -> None:
    """Raises ValueError naming the problem if `mdp` is malformed.

    Runs on concrete values only: inside `jit` (traced leaves) it checks the static
    fields and the shapes and skips value checks, which cannot raise there.
    """
    if not isinstance(mdp.horizon, (int, np.integer)) or isinstance(mdp.horizon, bool):
        raise ValueError(f"horizon must be a Python int, got {mdp.horizon!r}.")
    if mdp.horizon <= 0:
        raise ValueError(f"horizon must be >= 1, got {mdp.horizon}.")
    if not 0.0 <= float(mdp.discount) <= 1.0:
        raise ValueError(f"discount must lie in [0, 1], got {mdp.discount}.")
    if (mdp.next_state is None) == (mdp.transition is None):
        raise ValueError("Give exactly one of next_state [S, A] or transition [S, A, S].")
    if mdp.init.ndim != 1:
        raise ValueError(f"init must have shape [S], got {tuple(mdp.init.shape)}.")
    num_states = mdp.init.shape[0]
    if num_states == 0:
        raise ValueError("init is empty: an MDP needs at least one state.")
    if mdp.next_state is not None:
        if mdp.next_state.ndim != 2 or mdp.next_state.shape[0] != num_states:
            raise ValueError(
                f"next_state must have shape [S, A] = [{num_states}, A], "
                f"got {tuple(mdp.next_state.shape)}."
            )
        shape_sa = mdp.next_state.shape
    else:
        p = mdp.transition
        if p.ndim != 3 or p.shape[0] != num_states or p.shape[2] != num_states:
            raise ValueError(
                f"transition must have shape [S, A, S] = [{num_states}, A, {num_states}], "
                f"got {tuple(p.shape)}."
            )
        shape_sa = p.shape[:2]
    if shape_sa[1] == 0:
        raise ValueError("The MDP has no actions (A = 0).")
    if mdp.action_mask is not None and mdp.action_mask.shape != shape_sa:
        raise ValueError(
            f"action_mask must have shape [S, A] = {list(shape_sa)}, "
            f"got {tuple(mdp.action_mask.shape)}."
        )

    init = _concrete(raw_init if raw_init is not None else mdp.init)
    if init is not None:
        init = init.astype(np.float64)
        if not np.all(np.isfinite(init)) or np.any(init < 0):
            raise ValueError("init must be a probability vector: found a negative or NaN entry.")
        if abs(init.sum() - 1.0) > _ATOL:
            raise ValueError(f"init must sum to 1, it sums to {init.sum():.6g}.")
    if mdp.next_state is not None:
        table = _concrete(raw_table if raw_table is not None else mdp.next_state)
        if table is not None and table.size:
            if table.min() < 0 or table.max() >= num_states:
                raise ValueError(
                    f"next_state indices must lie in [0, {num_states - 1}], "
                    f"found range [{table.min()}, {table.max()}]."
                )
    else:
        table = _concrete(raw_table if raw_table is not None else mdp.transition)
        if table is not None:
            table = table.astype(np.float64)
            if not np.all(np.isfinite(table)) or np.any(table < 0):
                raise ValueError("transition probabilities must be finite and non-negative.")
            sums = table.sum(-1)
            bad = np.argwhere(np.abs(sums - 1.0) > _ATOL)
            if bad.size:
                s, a = bad[0]
                raise ValueError(
                    f"transition rows must sum to 1 over s'; row (s={s}, a={a}) sums to "
                    f"{sums[s, a]:.6g} ({len(bad)} bad rows)."
                )
    mask = _concrete(mdp.action_mask)
    if mask is not None:
        empty = np.flatnonzero(~mask.any(-1))
        if empty.size:
            raise ValueError(
                f"Every state needs at least one allowed action; state {empty[0]} has none "
                f"({empty.size} such states)."
            )


# Moves are (dy, dx) with y growing downwards; the order matches imitation's examples.
KING_MOVES = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
ROOK_MOVES = ((-1, 0), (0, -1), (0, 1), (1, 0))


def grid_mdp(
    height: int,
    width: int,
    *,
    moves: int = 8,
    horizon: int,
    discount: float = 1.0,
    stay: bool = False,
    off_grid: str = "clip",
    init: jax.typing.ArrayLike | None = None,
    dtype: jnp.dtype | None = None,
) -> TabularMDP:
    """Builds a deterministic grid world; state s = y * width + x.

    Args:
      height, width: grid size; S = height * width.
      moves: 8 (king moves, SpriteWorld's 8-connected grid) or 4 (rook moves).
      horizon: T.
      discount: gamma.
      stay: add a final "stay" action (A = moves + 1).
      off_grid: the rule for a move that would leave the grid. "clip" clamps each
        coordinate to the grid, so the agent slides along (or stays at) the border;
        "mask" forbids the move through `action_mask`.
      init: [S] start distribution; uniform when None.
      dtype: float dtype of init.

    Returns:
      A TabularMDP with next_state [S, A].
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"grid size must be positive, got {height}x{width}.")
    if moves not in (4, 8):
        raise ValueError(f"moves must be 4 or 8, got {moves}.")
    if off_grid not in ("clip", "mask"):
        raise ValueError(f"off_grid must be 'clip' or 'mask', got {off_grid!r}.")
    deltas = list(KING_MOVES if moves == 8 else ROOK_MOVES) + ([(0, 0)] if stay else [])
    ys, xs = np.divmod(np.arange(height * width), width)
    ny = ys[:, None] + np.array([d[0] for d in deltas])[None]
    nx = xs[:, None] + np.array([d[1] for d in deltas])[None]
    inside = (ny >= 0) & (ny < height) & (nx >= 0) & (nx < width)
    nxt = np.clip(ny, 0, height - 1) * width + np.clip(nx, 0, width - 1)
    num_states = height * width
    if init is None:
        init = np.full(num_states, 1.0 / num_states)
    return TabularMDP.from_next_states(
        nxt,
        init,
        horizon,
        discount,
        action_mask=inside if off_grid == "mask" else None,
        dtype=dtype,
    )


ORIENTATIONS = ("N", "E", "S", "W")
_HEADING = ((-1, 0), (0, 1), (1, 0), (0, -1))  # (dy, dx) for N, E, S, W
FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2


def oriented_grid_mdp(
    free: jax.typing.ArrayLike,
    *,
    horizon: int,
    discount: float = 1.0,
    init: jax.typing.ArrayLike | None = None,
    dtype: jnp.dtype | None = None,
) -> TabularMDP:
    """Builds a grid x heading MDP with forward / turn-left / turn-right actions.

    State s = (y * width + x) * 4 + o with o indexing N, E, S, W. Forward moves one
    cell along the heading; into a blocked cell or off the grid it leaves the state
    unchanged. Turns rotate by 90 degrees in place. Blocked cells stay states (so the
    indexing is a plain grid) but are unreachable from free ones.

    Args:
      free: [H, W] bool, True for walkable cells.
      horizon: T.
      discount: gamma.
      init: [S] start distribution, S = 4 * H * W; uniform over free cells when None.
      dtype: float dtype of init.
    """
    free = np.asarray(free, bool)
    if free.ndim != 2 or not free.any():
        raise ValueError(f"free must be a [H, W] bool map with a free cell, got {free.shape}.")
    height, width = free.shape
    s = np.arange(height * width * 4)
    cell, o = np.divmod(s, 4)
    y, x = np.divmod(cell, width)
    dy, dx = np.array(_HEADING).T
    fy, fx = y + dy[o], x + dx[o]
    ok = (fy >= 0) & (fy < height) & (fx >= 0) & (fx < width)
    ok &= free[np.clip(fy, 0, height - 1), np.clip(fx, 0, width - 1)]
    forward = np.where(ok, (fy * width + fx) * 4 + o, s)
    left = cell * 4 + (o - 1) % 4
    right = cell * 4 + (o + 1) % 4
    nxt = np.stack([forward, left, right], axis=1)
    if init is None:
        init = np.repeat(free.ravel().astype(np.float64), 4)
        init /= init.sum()
    return TabularMDP.from_next_states(nxt, init, horizon, discount, dtype=dtype)


__all__ = [
    "TabularMDP",
    "validate",
    "grid_mdp",
    "oriented_grid_mdp",
    "KING_MOVES",
    "ROOK_MOVES",
    "ORIENTATIONS",
    "FORWARD",
    "TURN_LEFT",
    "TURN_RIGHT",
]
