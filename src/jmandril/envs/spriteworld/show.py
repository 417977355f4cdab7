"""Pictures of SpriteWorld: the sprite sheet and example tasks."""

from __future__ import annotations

import os

import numpy as np

from jmandril.envs.spriteworld import dataset as dataset_lib
from jmandril.envs.spriteworld import sprites as sprites_lib
from jmandril.plotting import pyplot as _pyplot
from jmandril.plotting import save_png as _save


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


def show_dataset(
    root: str | os.PathLike, out: str | os.PathLike, *, split: str = "meta_val",
    tasks: int | None = None, demos: int = 3,
) -> None:
    """Draws, for a few tasks (default: 4, or all the split holds if fewer), the image,
    the true cost, expert visitations and demos."""
    plt = _pyplot()
    data = dataset_lib.load_split(root, split)
    tasks = min(4, data.num_tasks) if tasks is None else tasks
    if not 1 <= tasks <= data.num_tasks:
        raise ValueError(f"--tasks must lie in [1, {data.num_tasks}] for {split}, got {tasks}.")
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
        for j, (ax, (pic, title, cmap)) in enumerate(zip(axes[row], panels, strict=True)):
            extent = (-0.5, 19.5, 19.5, -0.5)
            im = ax.imshow(pic, cmap=cmap, extent=extent, interpolation="nearest")
            ax.set_title(title, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
            if cmap is not None:  # the maps' scales: cost per step, visits per episode
                bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
                bar.ax.tick_params(labelsize=6)
                bar.set_label("cost per step" if j == 1 else "expected visits", fontsize=6)
        for k in range(min(demos, data.num_demos)):
            ys, xs = np.divmod(data.demo_states[row, 0, k].astype(int), 20)
            line, = axes[row, 3].plot(xs, ys, "-o", ms=2.5, lw=1.2)
            axes[row, 3].plot(xs[0], ys[0], "s", ms=6, mfc="white", mec=line.get_color(),
                              label="start" if k == 0 else None)
        if demos:
            axes[row, 3].legend(fontsize=6, loc="lower right", handlelength=1)
        goal = data.unit_cells[row, 0, 0].reshape(20, 20)
        gy, gx = np.nonzero(goal)
        axes[row, 1].scatter(gx, gy, marker="*", s=12, c="cyan", label="goal")
        axes[row, 1].legend(fontsize=6, loc="lower right", handlelength=1)
    fig.suptitle(f"SpriteWorld {split}: goal cells starred on the cost map; each demo's "
                 "start a square", fontsize=10)
    # Room for the title above the first row's panel titles, however many rows.
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.45 / fig.get_figheight()))
    _save(fig, out)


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
