"""jmandril: few-shot inverse RL by meta-learning (MandRIL) in JAX.

Modules:
  mdp       tabular MDPs as pytrees, grid constructors.
  planning  soft / hard value iteration, visitations, policy evaluation, sampling.
  irl       MaxEnt IRL losses and the expected value difference.
"""

from jmandril import irl, mdp, planning
from jmandril.irl import (
    demo_visitation_counts,
    evd_of_reward,
    expected_return,
    expected_value_difference,
    maxent_nll,
    maxent_nll_from_visitations,
)
from jmandril.mdp import TabularMDP, grid_mdp, oriented_grid_mdp
from jmandril.planning import (
    hard_value_iteration,
    policy_evaluation,
    sample_trajectories,
    sample_trajectory,
    soft_value_iteration,
    soft_visitations_batched,
    state_action_visitations,
    state_visitations,
    visitation_counts,
)

__version__ = "0.1.0"

__all__ = [
    "irl",
    "mdp",
    "planning",
    "TabularMDP",
    "grid_mdp",
    "oriented_grid_mdp",
    "soft_value_iteration",
    "hard_value_iteration",
    "soft_visitations_batched",
    "state_visitations",
    "state_action_visitations",
    "visitation_counts",
    "policy_evaluation",
    "sample_trajectory",
    "sample_trajectories",
    "maxent_nll",
    "maxent_nll_from_visitations",
    "demo_visitation_counts",
    "expected_return",
    "expected_value_difference",
    "evd_of_reward",
]
