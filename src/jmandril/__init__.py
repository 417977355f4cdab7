"""jmandril: few-shot inverse RL by meta-learning (MandRIL, Xu et al. 2019) in JAX.

Modules, bottom to top:
  mdp        tabular MDPs as pytrees, grid constructors.
  planning   soft / hard value iteration, visitations, policy evaluation, sampling.
  irl        MaxEnt IRL losses and the expected value difference.
  nets       reward nets (Flax Linen): Table 2's CNN, the conditional baselines, Table 3.
  parallel   task batching and data-parallel meta-gradients over devices.
  maml       MandRIL: the inner SGD steps and the meta-loss.
  family     the environment-family protocol that `train` drives.
  prior      a prior over your own task family: Task, fit_prior, adapt, maxent_irl.
  envs       SpriteWorld and Houses: generators, data sets, methods.
  train      the training step and the loop around it; evaluate, report: meta-test.

Names are imported on first use, so `import jmandril` (and the CLI's --help) does not
start JAX.
"""

import importlib

__version__ = "0.2.0"

_EXPORTS = {
    "irl": ("demo_visitation_counts", "evd_of_reward", "expected_return",
            "expected_value_difference", "maxent_nll", "maxent_nll_from_visitations"),
    "mdp": ("TabularMDP", "grid_mdp", "oriented_grid_mdp"),
    "planning": ("hard_value_iteration", "policy_evaluation", "sample_trajectories",
                 "sample_trajectory", "soft_value_iteration", "soft_visitations_batched",
                 "state_action_visitations", "state_visitations", "visitation_counts"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
_MODULES = ("irl", "mdp", "planning", "nets", "maml", "parallel", "family", "config",
            "prior", "envs", "train", "tuning", "evaluate", "report")

__all__ = ["irl", "mdp", "planning", *sorted(_WHERE)]


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"jmandril.{_WHERE[name]}"), name)
    if name in _MODULES:
        return importlib.import_module(f"jmandril.{name}")
    raise AttributeError(f"module 'jmandril' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_WHERE) | set(_MODULES))
