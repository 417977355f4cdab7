"""Pictures of SpriteWorld: the sprite sheet and example tasks."""

from __future__ import annotations

import os

import numpy as np

from jmandril.envs.spriteworld import dataset as dataset_lib
from jmandril.envs.spriteworld import sprites as sprites_lib
from jmandril.io import atomic_path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out: str | os.PathLike) -> None:
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def _poses_on_checker(lib: sprites_lib.SpriteLibrary, unit: int) -> np.ndarray:
    """Unit `unit`'s poses side by side over a grey checker, uint8 [16, 16 * P, 3]."""
    strip = np.concatenate(list(lib.rgba[unit]), axis=1).astype(float)
    checker = (np.indices(strip.shape[:2]).sum(0) // 2 % 2)[..., None] * 40 + 180
    alpha = strip[..., 3:] / 255
    return (alpha * strip[..., :3] + (1 - alpha) * checker).astype(np.uint8)


def show_sprites(out: str | os.PathLike) -> None:
    """Draws every unit and pose on a checker background, held-out units in red."""
    plt = _pyplot()
    lib = sprites_lib.build_library()
    cols = 12
    rows = -(-len(lib.names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 1.3, rows * 0.75))
    for ax in axes.ravel():
        ax.axis("off")
    for u, name in enumerate(lib.names):
        ax = axes.ravel()[u]
        ax.imshow(_poses_on_checker(lib, u))
        colour = "red" if name in sprites_lib.HELD_OUT else "black"
        kind = "B" if lib.is_building[u] else "C"
        ax.set_title(f"{name} ({kind})", fontsize=6, color=colour)
    fig.suptitle(f"{len(lib.names)} units (B: building, 1 pose; C: character, "
                 f"{sprites_lib.POSES_PER_CHARACTER} poses); red: held out", fontsize=9)
    fig.tight_layout()
    _save(fig, out)
    plt.close(fig)


def show_dataset(
    root: str | os.PathLike, out: str | os.PathLike, *, split: str = "meta_val",
    tasks: int = 4, demos: int = 3,
) -> None:
    """Draws, for a few tasks, the image, the true cost, expert visitations and demos."""
    plt = _pyplot()
    data = dataset_lib.load_split(root, split)
    tasks = min(tasks, data.num_tasks)
    fig, axes = plt.subplots(tasks, 4, figsize=(11, 2.8 * tasks), squeeze=False)
    for row in range(tasks):
        img = data.image[row, 0]
        cost = data.cost[row, 0].reshape(20, 20)
        visits = data.expert_visitations[row, 0].sum(0).reshape(20, 20)
        panels = [
            (img, "image (training env.)", None),
            (cost, "true cost (goal 0, obstacles 8)", "magma_r"),
            (visits, "expert visitations", "viridis"),
            (img, f"{demos} demos", None),
        ]
        for ax, (pic, title, cmap) in zip(axes[row], panels, strict=True):
            extent = (-0.5, 19.5, 19.5, -0.5)
            ax.imshow(pic, cmap=cmap, extent=extent, interpolation="nearest")
            ax.set_title(title, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        for k in range(min(demos, data.num_demos)):
            ys, xs = np.divmod(data.demo_states[row, 0, k].astype(int), 20)
            axes[row, 3].plot(xs, ys, "-o", ms=2.5, lw=1.2)
        goal = data.unit_cells[row, 0, 0].reshape(20, 20)
        gy, gx = np.nonzero(goal)
        axes[row, 1].scatter(gx, gy, marker="*", s=12, c="cyan")
    fig.suptitle(f"SpriteWorld {split}: goal cells starred on the cost map", fontsize=10)
    fig.tight_layout()
    _save(fig, out)
    plt.close(fig)


def show_rewards(
    run_dir: str, root: str | os.PathLike, out: str | os.PathLike, *,
    split: str = "test_new_positions", tasks: int = 3, demos: int = 5,
) -> None:
    """Draws, per task, the true cost beside the learned reward (test environment)
    before and after adaptation on `demos` demos, for a run and for learning from
    scratch. Rewards are drawn negated, as costs, so that all panels read alike."""
    import jax

    from jmandril import evaluate, methods
    from jmandril import train as train_lib

    plt = _pyplot()
    method, cfg, params = train_lib.load_params(run_dir, "best")
    data = methods.to_device(dataset_lib.load_split(root, split))
    tasks = min(tasks, data.num_tasks)
    fig, axes = plt.subplots(tasks, 5, figsize=(13, 2.8 * tasks), squeeze=False)
    for row in range(tasks):
        prior, adapted = evaluate.adapted_rewards(
            method, cfg, params, data, row, num_demos=demos, steps=cfg.adapt_steps,
            lr=cfg.inner_lr)
        init, scratch = evaluate.adapted_rewards(
            method, cfg, None, data, row, num_demos=demos, steps=cfg.scratch_steps,
            lr=cfg.scratch_lr, optimizer="adam", key=jax.random.key(row))
        del init
        panels = [
            (np.asarray(data.image[row, 1]), "test env. image"),
            (np.asarray(data.cost[row, 1]), "true cost"),
            (-prior, f"{method} prior (-reward)"),
            (-adapted, f"{method} after {cfg.adapt_steps} steps"),
            (-scratch, f"scratch after {cfg.scratch_steps} steps"),
        ]
        for ax, (pic, title) in zip(axes[row], panels, strict=True):
            if pic.ndim == 1:
                ax.imshow(pic.reshape(20, 20), cmap="magma_r")
            else:
                ax.imshow(pic)
            ax.set_title(title, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{split}: rewards learned from {demos} demos of the training environment, "
                 "shown in the test environment", fontsize=10)
    fig.tight_layout()
    _save(fig, out)
    plt.close(fig)


def show_units(out: str | os.PathLike, rows: dict[str, list[tuple[int, str]]]) -> None:
    """Draws chosen units (every pose, on the checker), one labelled row per group.

    Args:
      rows: group label -> [(unit id, caption), ...].
    """
    if not rows or not any(rows.values()):
        raise ValueError("show_units needs at least one unit to draw.")
    plt = _pyplot()
    lib = sprites_lib.build_library()
    cols = max(len(units) for units in rows.values())
    fig, axes = plt.subplots(len(rows), cols, figsize=(cols * 1.5, len(rows) * 1.1),
                             squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for r, (label, units) in enumerate(rows.items()):
        axes[r, 0].text(-0.1, 0.5, label, transform=axes[r, 0].transAxes, ha="right",
                        va="center", fontsize=7)
        for c, (u, caption) in enumerate(units):
            axes[r, c].imshow(_poses_on_checker(lib, u))
            axes[r, c].set_title(f"{u} {lib.names[u]}\n{caption}", fontsize=6)
    fig.tight_layout()
    _save(fig, out)
    plt.close(fig)
