"""Figures from results: EVD against demonstrations (the paper's Figs. 4, 5, 7), learned
rewards, training curves, and Houses' success rates and success-by-step curves."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from jmandril import evaluate, plotting
from jmandril import train as train_lib
from jmandril.envs.spriteworld import dataset as dataset_lib
from jmandril.envs.spriteworld import methods
from jmandril.report.houses import HOUSES_IRL, HOUSES_NAMES, mean_curve
from jmandril.report.results import GROUPS, HOUSES_SPLITS, TEST_SPLITS, _metric_parts, _ref_key
from jmandril.report.tables import LABELS, REF_LABELS, _curves, _low_high, _prior, footer


def plot(results: dict, out: str, metric_env: str = "test", kind: str = "hard") -> None:
    """Draws EVD against the number of demos, one line per method with its 95% CI
    band, one panel per split, with the reference lines (the paper's Figs. 4/5/7;
    `kind` "hard" is their policy, "soft" the MaxEnt one)."""
    plt = plotting.pyplot()
    metric = f"evd_{metric_env}_{kind}"
    _metric_parts(metric)
    demos = results["demos"]
    fig, axes = plt.subplots(1, len(TEST_SPLITS), figsize=(5 * len(TEST_SPLITS), 3.8),
                             sharey=True)
    gaps = False
    for ax, split in zip(axes, TEST_SPLITS, strict=True):
        drawn = []  # methods with a line already: a second run of one is dashed
        for name, per in results["methods"].items():
            cells = per["splits"][split]
            mean = np.array([cells[str(n)][metric][0] for n in demos])
            low, high = np.array([_low_high(cells[str(n)], metric) for n in demos]).T
            gaps |= bool(np.isnan(mean).any())
            method = per.get("method", name)
            colour = plotting.colour(method)
            style = "--s" if method in drawn else "-o"
            drawn.append(method)
            ax.plot(demos, mean, style, label=LABELS.get(name, name), ms=4, color=colour)
            ax.fill_between(demos, low, high, color=colour, alpha=0.2)  # asymmetric
        refs = results["references"][split]
        for ref, style in (("zero", ":"), ("goal_unknown_oracle", "--"), ("true", "-")):
            if _ref_key(ref, metric_env, kind) in refs:  # old results: no soft references
                ax.axhline(refs[_ref_key(ref, metric_env, kind)][0], color="gray", ls=style,
                           lw=1, label=f"ref: {REF_LABELS[ref]}")
        prior = _prior(results, split, metric_env, kind)
        if prior is not None:
            ax.axhline(prior, color="black", ls="-.", lw=1, label="ref: MandRIL prior")
        ax.set_title(f"{split.replace('test_', '').replace('_', ' ')} ({metric_env} env.)")
        ax.set_xlabel("demonstrations")
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(demos, [str(n) for n in demos])
    axes[0].set_ylabel(f"expected value difference ({kind} policy)")
    note = "lines: mean over tasks; bands: 95% CI"
    if gaps:
        note += "; a gap: an adaptation diverged (NaN) on some test task"
    fig.suptitle(f"EVD against demonstrations, lower is better ({note})", fontsize=9)
    # Outside the panels, so that it never covers the data.
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))
    plotting.save_png(fig, out, footer=footer(results))


def _conditional_reward_fn(run_dir: str):
    """A conditional run's method and `(data, task, demos) -> reward [S]`: its reward of a
    task's test environment given `demos` demos of the training environment (their image
    and paths). The run is loaded once."""
    import jax.numpy as jnp

    method, cfg, params = train_lib.load_params(run_dir, "best")
    if cfg.env != methods.ENV or not methods.is_conditional(method):
        raise ValueError(f"{run_dir} is a {cfg.env} {method} run, not a SpriteWorld "
                         "conditional (democond, lstm) run.")
    fn = methods.reward_fn(method, cfg)

    def reward(data, task: int, demos: int) -> np.ndarray:
        inputs = (data.image[task, 1], data.image[task, 0],
                  data.demo_states[task, 0, :demos], jnp.full((demos,), 1.0 / demos, jnp.float32))
        return np.asarray(fn(params, inputs))

    return method, reward


def plot_rewards(
    run_dir: str, root: str, out: str, *, split: str = "test_new_positions",
    tasks: int | None = None, demos: int | None = None, conditional: Sequence[str] = (),
    adapt: tuple[float, int] | None = None, scratch: tuple[float, int] | None = None,
) -> None:
    """Draws, per task, the test environment's image and true cost beside a run's learned
    reward before and after adapting on `demos` demos of the training environment, and
    learning from scratch's; then, for each run in `conditional` (democond, lstm), its
    reward given those demos. Each reward panel has its own colour scale (a reward's
    scale is arbitrary): light = attractive (a high reward), dark = avoided.

    adapt, scratch: (step size, step count) of the run's SGD adaptation and of learning
    from scratch (e.g. what meta-val picked); default: the config's inner_lr and
    adapt_steps, scratch_lr and scratch_steps."""
    import jax

    plt = plotting.pyplot()
    method, cfg, params = train_lib.load_params(run_dir, "best")
    if cfg.env != methods.ENV or methods.is_conditional(method):
        raise ValueError(f"{run_dir} is a {cfg.env} {method} run; reward pictures are drawn "
                         "for SpriteWorld's mandril and pretrain runs (a conditional run "
                         "goes in `conditional`).")
    split_data = dataset_lib.load_split(root, split)
    half = split_data.demo_states.shape[2] // 2
    # Defaults (3 tasks, 5 demos) shrink to what a small data set holds.
    tasks = min(3, split_data.num_tasks) if tasks is None else tasks
    demos = min(5, half) if demos is None else demos
    if not 1 <= demos <= half:
        raise ValueError(f"--demos must lie in [1, {half}] for {root}, got {demos}.")
    if not 1 <= tasks <= split_data.num_tasks:
        raise ValueError(f"--tasks must lie in [1, {split_data.num_tasks}] for {split}, "
                         f"got {tasks}.")
    data = methods.to_device(split_data)
    cond_fns = [_conditional_reward_fn(run) for run in conditional]  # refused before drawing
    columns = 5 + len(conditional)
    fig, axes = plt.subplots(tasks, columns, figsize=(3.0 * columns, 3.0 * tasks),
                             squeeze=False)
    adapt_lr, adapt_steps = adapt or (cfg.inner_lr, cfg.adapt_steps)
    scratch_lr, scratch_steps = scratch or (cfg.scratch_lr, cfg.scratch_steps)
    for row in range(tasks):
        prior, adapted = methods.adapted_rewards(
            method, cfg, params, data, row, num_demos=demos, steps=adapt_steps, lr=adapt_lr)
        _, from_scratch = methods.adapted_rewards(
            method, cfg, None, data, row, num_demos=demos, steps=scratch_steps,
            lr=scratch_lr, optimizer="adam", key=jax.random.key(row))
        panels = [
            (np.asarray(data.image[row, 1]), "test env. image"),
            (-np.asarray(data.cost[row, 1]), "true reward (-cost)"),
            (prior, f"{LABELS.get(method, method)} prior"),
            (adapted, f"after {adapt_steps} steps at {adapt_lr:g}"),
            (from_scratch, f"scratch after {scratch_steps} steps at {scratch_lr:g}"),
        ]
        for cond, reward in cond_fns:
            panels.append((reward(data, row, demos), f"{LABELS.get(cond, cond)}, {demos} demos"))
        for ax, (pic, title) in zip(axes[row], panels, strict=True):
            if pic.ndim == 1:
                im = ax.imshow(pic.reshape(20, 20), cmap="magma")
                fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
            else:
                ax.imshow(pic)
            ax.set_title(title, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{split}, task 0-{tasks - 1}, training seed {cfg.seed}: rewards learned "
                 f"from {demos} demos of the training environment, shown in the test "
                 "environment (light = attractive)",
                 fontsize=9)
    # Room for the title above the first row's panel titles, however many rows.
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.45 / fig.get_figheight()))
    # The rewards are computed here and now (adaptation included), so the picture is
    # measured today on this machine, whenever the run was trained.
    plotting.save_png(fig, out, footer=plotting.measured_footer(
        [cfg.seed], [evaluate.measured()]))


def plot_training(results: dict, out: str) -> bool:
    """Draws every trained run's curves (`evaluate.training_curve`, kept with the
    results): its mean training loss between validations and its validation score,
    against steps, a line per run and seed. Returns False, drawing nothing, where the
    results keep no curves."""
    runs = [(name, per.get("method", name), curve)
            for name, per in results["methods"].items() for curve in _curves(per)]
    if not runs:
        return False
    plt = plotting.pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.8))
    styles = ("-", "--", ":", "-.")
    seeds = sorted({c.get("seed", 0) for _, _, c in runs}, key=str)
    drawn = set()
    for name, method, curve in runs:
        style = styles[seeds.index(curve.get("seed", 0)) % len(styles)]
        label = None if name in drawn else LABELS.get(name, name)
        drawn.add(name)
        colour = plotting.colour(name if name in plotting.METHOD_COLOURS else method)
        left.plot(curve["steps"], curve["loss"], style, color=colour, label=label, lw=1)
        right.plot(curve["steps"], curve["val"], style, color=colour, lw=1)
    left.set_title("training loss (mean since the last validation)")
    right.set_title("validation score (checkpoint rule; lower is better)")
    for ax in (left, right):
        ax.set_xlabel("training steps")
    fig.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle("Every trained run; line style: seed "
                 + ", ".join(f"{s} {st}" for s, st in zip(seeds, styles, strict=False)),
                 fontsize=9)
    fig.tight_layout()
    plotting.save_png(fig, out, footer=footer(results))
    return True


def plot_houses_training(per_seed: list[dict], path) -> bool:
    """`plot_training` of Houses' per-seed results: every trained run's curves, where
    the seeds keep them (protocol v2). Returns False, drawing nothing, where none do."""
    pooled = {"seeds": [r.get("seed", "?") for r in per_seed],
              "measured_per_seed": [r.get("measured", {}) for r in per_seed], "methods": {
                  name: {"method": name, "training": [
                      {"seed": r.get("seed", 0), **r["methods"][name]["training"]}
                      for r in per_seed if "training" in r["methods"].get(name, {})]}
                  for name in per_seed[0]["methods"]}}
    return plot_training(pooled, str(path))


def plot_houses(tab: dict, path, names: dict[str, str] | None = None,
                foot: str | None = None) -> None:
    """Bar chart of `houses_table` (mean, 95% CI as error bars), a panel a split;
    `foot` (`footer`) under it."""
    plt = plotting.pyplot()
    names = HOUSES_NAMES if names is None else names
    fig, axes = plt.subplots(1, len(HOUSES_SPLITS), figsize=(5.5 * len(HOUSES_SPLITS), 3.6),
                             sharey=True)
    shown = list(tab)
    width = 0.8 / len(shown)
    for ax, split in zip(axes, HOUSES_SPLITS, strict=True):
        for j, m in enumerate(shown):
            nan = {"mean": np.nan, "ci_low": np.nan, "ci_high": np.nan}
            vals = [tab[m][split].get(g, nan) for g in GROUPS]
            x = np.arange(len(GROUPS)) + (j - (len(shown) - 1) / 2) * width
            err = [[v["mean"] - v["ci_low"] for v in vals],
                   [v["ci_high"] - v["mean"] for v in vals]]
            ax.bar(x, [v["mean"] for v in vals], width, yerr=err,
                   label=names.get(m, m), capsize=2, color=plotting.colour(m))
        ax.set_xticks(np.arange(len(GROUPS)), GROUPS)
        ax.set_title(HOUSES_SPLITS[split])
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("success rate (%)")
    fig.suptitle("Success rate, mean over environments and seeds (error bars: the 95% CI "
                 "of the results page)", fontsize=9)
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    plotting.save_png(fig, path, dpi=120, footer=foot)


def plot_houses_curves(per_seed: list[dict], path, names: dict[str, str] | None = None) -> None:
    """TOTAL success (mean over seeds and environments) against adaptation steps."""
    plt = plotting.pyplot()
    names = HOUSES_NAMES if names is None else names
    fig, axes = plt.subplots(1, len(HOUSES_SPLITS), figsize=(5.0 * len(HOUSES_SPLITS), 3.4),
                             sharey=True)
    for ax, split in zip(axes, HOUSES_SPLITS, strict=True):
        for name in (m for m in per_seed[0]["methods"] if m in HOUSES_IRL):
            mean = mean_curve(per_seed, name, split)
            if mean is None:
                continue
            ax.plot(np.arange(mean.size), mean, marker=".", label=names.get(name, name),
                    color=plotting.colour(name))
        ax.set_title(HOUSES_SPLITS[split])
        ax.set_xlabel("adaptation steps on the 5 demos")
        ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True, steps=[1, 2, 5, 10]))
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("success rate (%), TOTAL")
    axes[-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    plotting.save_png(fig, path, dpi=120, footer=footer(per_seed))

