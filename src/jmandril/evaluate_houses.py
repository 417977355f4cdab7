"""Houses evaluation: every method adapts per held-out environment on its 5 demos, and
its success rate is tabulated as TEST / UNSEEN HOUSES x PICK / NAV / TOTAL (Table 5).

A method's success in an environment is the probability that the agent is in a goal
state at t = T-1 from the environment's randomised start, under the policy that is
optimal for the learned reward (mandril, pretrain, scratch) or under the learned
policy itself (bc, dagger); see `methods_houses`.
"""

from __future__ import annotations

import csv
import io

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jmandril.config import Config
from jmandril.envs.houses import methods as M
from jmandril.envs.houses import task as task_lib

SPLITS = {"test": "TEST", "unseen": "UNSEEN HOUSES"}
GROUPS = ("PICK", "NAV", "TOTAL")
REFERENCES = ("expert", "zero_reward")
IRL_METHODS = ("mandril", "pretrain", "scratch")  # the ones with a curve over steps


def evaluate_split(
    cfg: Config,
    priors: dict,
    split: M.HouseSplit,
    *,
    key: jax.Array,
    num_demos: int = 5,
    methods: tuple[str, ...] = M.METHODS,
    progress: bool = True,
    desc: str = "",
) -> dict[str, np.ndarray]:
    """Success rate of each method in each environment of `split`.

    Args:
      cfg: the Houses config (adaptation and baseline settings).
      priors: trained parameters for "mandril" and "pretrain" (those methods are
        skipped where missing).
      key: per-environment keys for the from-scratch methods are folded from it.

    Returns:
      {method: [N] success rates, "<method>_curve": [N, steps + 1] for the IRL methods,
       "expert", "zero_reward": [N], "kind": [N]}.
    """
    out: dict[str, list] = {}
    adapt = M.Rule(cfg.adapt_steps, cfg.inner_lr)
    scratch = M.Rule(cfg.scratch_steps, cfg.scratch_lr, cfg.houses.momentum)
    for i in tqdm(range(split.num_envs), desc=desc or "houses evaluation", disable=not progress):
        row = jax.tree_util.tree_map(lambda x, i=i: x[i], split)
        k = jax.random.fold_in(key, i)
        res = {}
        for method in methods:
            if method in ("mandril", "pretrain"):
                if method not in priors:
                    continue
                curve = M.adapt_irl(priors[method], row, adapt, num_demos)
            elif method == "scratch":
                curve = M.adapt_irl(M.init_params("scratch", cfg, k), row, scratch, num_demos)
            else:
                rounds = num_demos if method == "dagger" else 0
                res[method] = M.clone(jax.random.fold_in(k, 1), row, num_demos=num_demos,
                                      steps=cfg.houses.bc_steps, lr=cfg.houses.bc_lr,
                                      dagger_rounds=rounds,
                                      dagger_steps=cfg.houses.dagger_steps)
                continue
            res[method], res[f"{method}_curve"] = curve[-1], curve
        log_pi, _ = M._expert(row.next_state, row.init, row.success)
        res["expert"] = float(task_lib.success_rate(M.env_mdp(row), row.success, log_pi))
        res["zero_reward"] = float(M.reward_success(row, jnp.zeros_like(row.success)))
        res["kind"] = int(row.kind)
        for name, v in res.items():
            out.setdefault(name, []).append(v)
    return {k: np.asarray(v) for k, v in out.items()}


def table(per_seed: list[dict[str, dict[str, np.ndarray]]], methods) -> dict:
    """Mean (over seeds) success in % per split x group, and its std over seeds.

    Args:
      per_seed: for each seed, {split: evaluate_split's output}.

    Returns:
      {method: {split: {group: {"mean": %, "std": %, "envs": environments per seed}}}}.
    """
    out = {}
    for method in methods:
        out[method] = {}
        for split in SPLITS:
            out[method][split] = {}
            for group in GROUPS:
                vals = []
                for res in per_seed:
                    r = res[split]
                    if method not in r:
                        continue
                    pick = r["kind"] == task_lib.PICK_TO_ROOM
                    mask = pick if group == "PICK" else ~pick if group == "NAV" else \
                        np.ones_like(pick)
                    if mask.any():  # a group may be empty in a small evaluation
                        vals.append(100.0 * float(np.mean(r[method][mask])))
                        count = int(mask.sum())
                if vals:
                    out[method][split][group] = {"mean": float(np.mean(vals)),
                                                 "std": float(np.std(vals)), "envs": count}
    return out


def markdown(tab: dict, names: dict[str, str] | None = None) -> str:
    """Table 5's layout as a Markdown table (mean over seeds, +- std)."""
    names = names or {}
    head = "| method | " + " | ".join(f"{SPLITS[s]} {g}" for s in SPLITS for g in GROUPS) + " |"
    lines = [head, "|" + "---|" * (1 + len(SPLITS) * len(GROUPS))]
    for method, by_split in tab.items():
        cells = []
        for s in SPLITS:
            for g in GROUPS:
                v = by_split.get(s, {}).get(g)
                cells.append(f"{v['mean']:.1f} ± {v['std']:.1f}" if v else "–")
        lines.append(f"| {names.get(method, method)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def csv_text(tab: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "split", "group", "mean_success_pct", "std_over_seeds_pct", "envs"])
    for method, by_split in tab.items():
        for s, by_group in by_split.items():
            for g, v in by_group.items():
                w.writerow([method, s, g, f"{v['mean']:.3f}", f"{v['std']:.3f}", v["envs"]])
    return buf.getvalue()


def load_splits(data_dir: str, eval_envs: int = 0) -> dict[str, M.HouseSplit]:
    """The held-out splits on the device (their first `eval_envs` environments; 0: all)."""
    from jmandril.envs.houses import dataset

    if eval_envs < 0:
        raise ValueError(f"eval_envs must be >= 0 (0: every environment), got {eval_envs}.")
    out = {}
    for s in SPLITS:
        n = dataset.read_manifest(data_dir)["splits"][s]["num_envs"]
        rows = np.arange(min(n, eval_envs) if eval_envs else n)
        out[s] = M.to_device(M.load_fields(data_dir, s, rows))
    return out


def _load_runs(runs: list[str]) -> tuple[dict, Config]:
    """The runs' trained parameters by method, and the first run's config."""
    from jmandril import train

    if not runs:
        raise ValueError("give at least one Houses run directory (mandril or pretrain).")
    priors, cfg = {}, None
    for run in runs:
        method, run_cfg, params = train.load_params(run)
        if run_cfg.env != "houses":
            raise ValueError(f"{run} is a {run_cfg.env} run, not a Houses run.")
        if method in priors:
            raise ValueError(f"two {method} runs given; evaluate one per method.")
        priors[method] = params
        cfg = cfg or run_cfg
    return priors, cfg


def evaluate_runs(runs: list[str], data: dict[str, M.HouseSplit], *, seed: int = 0,
                  progress: bool = True) -> tuple[Config, dict[str, dict[str, np.ndarray]]]:
    """Evaluates trained Houses runs (at most one per method) and the untrained baselines
    (per-task IRL, BC, DAgger, with the first run's config) on every split.

    Returns:
      the config used for the baselines, and {split: `evaluate_split` output} with the
      IRL methods' success after the config's step counts (see `at_steps`).
    """
    priors, cfg = _load_runs(runs)
    key = jax.random.fold_in(jax.random.key(seed), 2)
    return cfg, {s: evaluate_split(cfg, priors, data[s], key=jax.random.fold_in(key, j),
                                   progress=progress, desc=f"seed {seed} {s}")
                 for j, s in enumerate(SPLITS)}


def validation_curves(runs: list[str], data_dir: str, *, seed: int = 0,
                      progress: bool = True) -> dict[str, np.ndarray]:
    """The IRL methods' success by adaptation step on the validation environments.

    Validation is the runs' own (`methods_houses.load_val`: environments training never
    used; on the cpu preset, in houses of their own). Returns `evaluate_split` output.
    """
    priors, cfg = _load_runs(runs)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), 2), len(SPLITS))
    return evaluate_split(cfg, priors, M.load_val(data_dir, cfg), key=key,
                          methods=IRL_METHODS, progress=progress, desc=f"seed {seed} validation")


def choose_steps(val: dict[str, np.ndarray]) -> dict[str, int]:
    """Per IRL method, the step count with the highest mean validation success (the
    fewest steps on a tie), at most the config's count (the curves' length - 1)."""
    return {m: int(np.argmax(val[f"{m}_curve"].mean(0))) for m in IRL_METHODS
            if f"{m}_curve" in val}


def at_steps(res: dict[str, dict[str, np.ndarray]], steps: dict[str, int]) -> dict:
    """{split: results} with each IRL method's success read after its chosen step count.

    Adaptation is deterministic and does not look ahead, so the curve's entry k is
    exactly the success of a run with k steps.
    """
    out = {}
    for split, r in res.items():
        out[split] = dict(r)
        for m, k in steps.items():
            if f"{m}_curve" in r:
                out[split][m] = r[f"{m}_curve"][:, k]
    return out


def plot(tab: dict, path, names: dict[str, str] | None = None) -> None:
    """Bar chart of `table` (mean over seeds, std as error bars), one panel per split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jmandril.io import atomic_path

    names = names or {}
    fig, axes = plt.subplots(1, len(SPLITS), figsize=(5.5 * len(SPLITS), 3.6), sharey=True)
    methods = list(tab)
    width = 0.8 / len(methods)
    for ax, split in zip(axes, SPLITS, strict=True):
        for j, m in enumerate(methods):
            vals = [tab[m][split].get(g, {"mean": np.nan, "std": 0.0}) for g in GROUPS]
            x = np.arange(len(GROUPS)) + (j - (len(methods) - 1) / 2) * width
            ax.bar(x, [v["mean"] for v in vals], width, yerr=[v["std"] for v in vals],
                   label=names.get(m, m), capsize=2)
        ax.set_xticks(np.arange(len(GROUPS)), GROUPS)
        ax.set_title(SPLITS[split])
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("success rate (%)")
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def plot_curves(per_seed: list[dict], path, names: dict[str, str] | None = None,
                methods=("mandril", "pretrain", "scratch")) -> None:
    """Success (TOTAL, mean over seeds and environments) against adaptation steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jmandril.io import atomic_path

    names = names or {}
    fig, axes = plt.subplots(1, len(SPLITS), figsize=(5.0 * len(SPLITS), 3.4), sharey=True)
    for ax, split in zip(axes, SPLITS, strict=True):
        for m in methods:
            curves = [r[split][f"{m}_curve"] for r in per_seed if f"{m}_curve" in r[split]]
            if not curves:
                continue
            mean = 100 * np.mean([c.mean(0) for c in curves], 0)
            ax.plot(np.arange(mean.size), mean, marker=".", label=names.get(m, m))
        ax.set_title(SPLITS[split])
        ax.set_xlabel("adaptation steps on the 5 demos")
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("success rate (%), TOTAL")
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def curve_table(per_seed: list[dict], methods=("mandril", "pretrain", "scratch"),
                steps=(0, 1, 2, 3, 5, 10, 20)) -> dict:
    """{method: {split: {step: mean TOTAL success %}}} over seeds and environments."""
    out = {}
    for m in methods:
        out[m] = {}
        for split in SPLITS:
            curves = [r[split][f"{m}_curve"] for r in per_seed if f"{m}_curve" in r[split]]
            if curves:
                mean = 100 * np.mean([c.mean(0) for c in curves], 0)
                out[m][split] = {int(k): float(mean[k]) for k in steps if k < mean.size}
    return out
