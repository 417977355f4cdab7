import json
import zipfile

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmandril import planning
from jmandril.envs import spriteworld as sw
from jmandril.envs.spriteworld import dataset, sprites, task, terrain

SIZES = {"meta_train": 12, "meta_val": 4, "test_new_positions": 4, "test_new_sprites": 4}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("sw") / "data"
    sw.generate(root, seed=7, sizes=SIZES, num_demos=6, progress=False)
    return root


@pytest.fixture(scope="module")
def library():
    return sw.build_library()


def test_the_library_has_enough_distinct_units_with_poses(library):
    assert len(library.names) >= 105 and len(set(library.names)) == len(library.names)
    assert set(sprites.HELD_OUT) <= set(library.names)
    assert len(library.seen_ids) >= 100
    chex.assert_shape(library.rgba, (len(library.names), 3, 16, 16, 4))
    flat = library.rgba.reshape(len(library.names), -1)
    assert len({row.tobytes() for row in flat}) == len(library.names)
    for u, building in enumerate(library.is_building):
        if building:
            assert library.num_poses[u] == 1
        else:
            poses = {library.rgba[u, p].tobytes() for p in range(3)}
            assert library.num_poses[u] == 3 and len(poses) == 3, library.names[u]
        for p in range(library.num_poses[u]):
            assert library.footprint[u, p].sum() >= 4  # several cells
    # Building and character names come from the appendix.
    assert "academy" in library.names and "zergling" in library.names


def test_every_adjacent_tile_pair_is_allowed():
    for side, opposite in (("E", "W"), ("S", "N")):
        np.testing.assert_array_equal(terrain.ALLOWED[side], terrain.ALLOWED[opposite].T)
    for seed in range(30):
        tiles = terrain.generate_terrain(np.random.default_rng(seed))
        chex.assert_shape(tiles, (20, 20))
        assert tiles.min() >= 0
        assert terrain.is_seamless(tiles)
    both = [set(terrain.TILE_CATEGORY[terrain.generate_terrain(np.random.default_rng(s))].ravel())
            for s in range(30)]
    assert sum(len(b) == 2 for b in both) >= 15  # most maps mix grass and dirt
    # is_seamless can fail: a grass meadow right next to dirt is not allowed.
    bad = np.zeros((2, 2), int)
    bad[0, 1] = terrain.TILE_NAMES.index("dirt_sand")
    assert not terrain.is_seamless(bad)


def test_sample_environment_shapes_costs_and_starts(library):
    rng = np.random.default_rng(0)
    env = sw.sample_environment(rng, library, library.seen_ids[:3], margin=0)
    chex.assert_shape(env.image, (80, 80, 3))
    chex.assert_shape([env.cost, env.init], (400,))
    chex.assert_shape(env.unit_cells, (3, 400))
    assert env.image.dtype == np.uint8
    np.testing.assert_array_equal(env.cost[env.unit_cells[0]], 0.0)
    np.testing.assert_array_equal(env.cost[env.unit_cells[1:].any(0)], 8.0)
    rest = ~env.unit_cells.any(0)
    cat = terrain.TILE_CATEGORY[env.tiles.astype(int)].ravel()
    np.testing.assert_array_equal(env.cost[rest], np.where(cat[rest] == terrain.DIRT, 1.0, 2.0))
    assert (env.init[env.unit_cells[1:].any(0)] == 0).all()
    np.testing.assert_allclose(env.init[env.init > 0], 1 / (env.init > 0).sum())


def test_same_seed_gives_byte_identical_data(tmp_path):
    sizes = {k: 2 for k in SIZES}
    for name in ("a", "b"):
        sw.generate(tmp_path / name, seed=3, sizes=sizes, num_demos=2, progress=False)
    sw.generate(tmp_path / "c", seed=4, sizes=sizes, num_demos=2, progress=False)
    for f in ("manifest.json", *(f"{s}.npz" for s in dataset.SPLITS)):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    assert (tmp_path / "a" / "meta_val.npz").read_bytes() != (
        tmp_path / "c" / "meta_val.npz"
    ).read_bytes()


def test_units_never_overlap_and_eval_units_respect_the_margin(data_dir):
    for split in dataset.SPLITS:
        d = sw.load_split(data_dir, split)
        assert (d.unit_cells.sum(2) <= 1).all(), split
        assert (d.unit_cells.sum(-1) >= 4).all()
        assert (d.units[:, 0] != d.units[:, 1]).all() and (d.units[:, 1] != d.units[:, 2]).all()
        if split != "meta_train":
            cells = d.unit_cells.any(2).reshape(-1, 20, 20)
            m = sw.EVAL_MARGIN
            assert not cells[:, :m].any() and not cells[:, -m:].any()
            assert not cells[:, :, :m].any() and not cells[:, :, -m:].any()


def test_held_out_units_never_appear_in_meta_train(data_dir, library):
    held = set(library.held_out_ids.tolist())
    for split in ("meta_train", "meta_val", "test_new_positions"):
        assert not held & set(sw.load_split(data_dir, split).units.ravel().tolist())
    assert set(sw.load_split(data_dir, "test_new_sprites").units.ravel().tolist()) <= held


def test_both_environments_share_units_and_goal_at_new_positions(data_dir):
    d = sw.load_split(data_dir, "meta_val")
    assert not np.array_equal(d.unit_cells[:, 0], d.unit_cells[:, 1])
    np.testing.assert_array_equal(d.unit_cells[:, 0].sum(-1) > 0, d.unit_cells[:, 1].sum(-1) > 0)


def test_every_demo_step_is_a_valid_transition_of_the_shared_grid(data_dir):
    nxt = np.asarray(sw.spriteworld_mdp().next_state)
    for split in dataset.SPLITS:
        d = sw.load_split(data_dir, split)
        s, a = d.demo_states.astype(int), d.demo_actions.astype(int)
        np.testing.assert_array_equal(nxt[s[..., :-1], a], s[..., 1:])
        obstacles = d.unit_cells[:, :, 1:].any(2)
        starts = np.take_along_axis(obstacles, s[..., 0], axis=-1)
        assert not starts.any()  # starts lie outside the obstacles


def test_the_cached_expert_is_the_maxent_policy_of_the_shared_dynamics(data_dir):
    # The transition table is the same in every task: the cached values and
    # visitations are reproduced from the one grid MDP and the task's cost.
    d = sw.load_split(data_dir, "meta_train")
    base = sw.spriteworld_mdp()
    for i in range(d.num_tasks):
        for e in range(2):
            lp = sw.expert_log_policy(d, i, e)
            chex.assert_shape(lp, (15, 400, 8))
            np.testing.assert_allclose(jax.nn.logsumexp(lp, -1), 0.0, atol=1e-4)
            mdp = base.replace(init=jnp.asarray(d.init[i, e]))
            v, lp2 = planning.soft_value_iteration(mdp, -jnp.asarray(d.cost[i, e]))
            np.testing.assert_allclose(v, d.expert_values[i, e], rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(
                planning.state_visitations(mdp, lp2), d.expert_visitations[i, e], atol=1e-5
            )


def test_expert_avoids_obstacles_prefers_dirt_and_ends_on_the_goal(data_dir):
    d = sw.load_split(data_dir, "meta_train")
    visits = d.expert_visitations.reshape(-1, 16, 400)[:, :-1]  # the T rewarded steps
    cells = d.unit_cells.reshape(-1, 3, 400)
    cost = d.cost.reshape(-1, 400)
    goal, obstacle = cells[:, 0], cells[:, 1:].any(1)
    free = ~goal & ~obstacle

    def density(mask):  # visitation per cell of a region, averaged over tasks
        return np.mean((visits.sum(1) * mask).sum(-1) / np.maximum(mask.sum(-1), 1))

    assert density(obstacle) < 0.02 * density(free)
    assert density(free & (cost == 1)) > 1.3 * density(free & (cost == 2))
    on_goal_last = (visits[:, -1] * goal).sum(-1)
    assert on_goal_last.mean() > 10 * goal.mean(-1).mean()
    assert (on_goal_last > (visits[:, 0] * goal).sum(-1)).all()


def test_demo_goal_stats_count_hand_made_demos_and_agree_with_the_expert(data_dir):
    d = sw.load_split(data_dir, "meta_train")
    goal = np.flatnonzero(d.cost[0, 0] == task.GOAL_COST)[0]
    other = np.flatnonzero(d.cost[0, 0] == 1.0)[0]
    states = d.demo_states.copy()
    states[0, 0, 0] = [goal] * 3 + [other] * (task.HORIZON - 3) + [goal]  # last state unrewarded
    states[0, 0, 1] = other
    stats = dataset.demo_goal_stats(d.replace(demo_states=states))
    assert stats["visits_goal"].shape == stats["steps_on_goal"].shape == (12, 6)
    assert stats["steps_on_goal"][0, 0] == 3 and stats["visits_goal"][0, 0]
    assert stats["steps_on_goal"][0, 1] == 0 and not stats["visits_goal"][0, 1]
    # Over all 12 x 6 sampled demos, the mean is the exact expectation up to sampling.
    stats = dataset.demo_goal_stats(d)
    sampled, exact = stats["steps_on_goal"].mean(), stats["expert_steps_on_goal"].mean()
    assert abs(sampled - exact) < 4 * stats["steps_on_goal"].std() / np.sqrt(72)


def test_loading_rejects_corrupt_old_and_foreign_data(data_dir, tmp_path,
                                                     rejects_mutated_manifests):
    import shutil

    def copy(name):
        dst = tmp_path / name
        shutil.copytree(data_dir, dst)
        return dst

    with pytest.raises(sw.DataError, match="no manifest.json"):
        sw.load_split(tmp_path, "meta_val")
    with pytest.raises(sw.DataError, match="unknown split"):
        sw.load_split(data_dir, "meta_test")

    old = copy("old")
    manifest = json.loads((old / "manifest.json").read_text())
    (old / "manifest.json").write_text(json.dumps({**manifest, "version": 0}))
    with pytest.raises(sw.DataError, match="format version 0"):
        sw.load_split(old, "meta_val")

    (old / "manifest.json").write_text(json.dumps({**manifest, "version": "1"}))
    with pytest.raises(sw.DataError, match="format version '1', this jmandril reads version 1"):
        sw.load_split(old, "meta_val")
    # Valid JSON of the wrong shape: each named by its field.
    shapes = {
        "splits is missing": lambda m: m.pop("splits"),
        "splits must be dict": lambda m: m.update(splits=list(m["splits"])),
        r"splits.meta_val.sha256 is missing": lambda m: m["splits"]["meta_val"].pop("sha256"),
        r"splits.meta_val.num_tasks must be int, got '4'":
            lambda m: m["splits"]["meta_val"].update(num_tasks="4"),
        "num_demos is missing": lambda m: m.pop("num_demos"),
        "seed must be int, got True": lambda m: m.update(seed=True),
        r"splits.meta_val must be an object": lambda m: m["splits"].update(meta_val=[]),
    }
    rejects_mutated_manifests(old, manifest, shapes, lambda r: sw.load_split(r, "meta_val"))

    foreign = copy("foreign")
    (foreign / "manifest.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(sw.DataError, match="not a jmandril-spriteworld manifest"):
        sw.load_split(foreign, "meta_val")
    (foreign / "manifest.json").write_text("{not json")
    with pytest.raises(sw.DataError, match="corrupt"):
        sw.load_split(foreign, "meta_val")

    truncated = copy("truncated")
    raw = (truncated / "meta_val.npz").read_bytes()
    (truncated / "meta_val.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(sw.DataError, match="checksum"):
        sw.load_split(truncated, "meta_val")
    with pytest.raises(sw.DataError, match="cannot be read"):
        sw.load_split(truncated, "meta_val", verify_hash=False)

    missing = copy("missing")
    (missing / "test_new_sprites.npz").unlink()
    with pytest.raises(sw.DataError, match="missing"):
        sw.load_split(missing, "test_new_sprites")

    reshaped = copy("reshaped")
    arrays = dict(np.load(reshaped / "meta_val.npz"))
    arrays["cost"] = arrays["cost"][:, :, :399]
    dataset._write_npz(reshaped / "meta_val.npz", arrays)
    with pytest.raises(sw.DataError, match="cost has shape"):
        sw.load_split(reshaped, "meta_val", verify_hash=False)

    bad_values = copy("bad_values")
    arrays = dict(np.load(bad_values / "meta_val.npz"))
    arrays["demo_actions"] = arrays["demo_actions"] + 8
    dataset._write_npz(bad_values / "meta_val.npz", arrays)
    with pytest.raises(sw.DataError,
                       match=r"demo_actions holds values in \[8, 15\], outside \[0, 7\]"):
        sw.load_split(bad_values, "meta_val", verify_hash=False)


def test_generation_refuses_to_overwrite_and_leaves_nothing_when_interrupted(
    data_dir, tmp_path, monkeypatch
):
    with pytest.raises(FileExistsError):
        sw.generate(data_dir, seed=7, sizes=SIZES, progress=False)

    calls = []

    def failing_write(path, arrays):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return original(path, arrays)

    original = dataset._write_npz
    monkeypatch.setattr(dataset, "_write_npz", failing_write)
    with pytest.raises(KeyboardInterrupt):
        sw.generate(tmp_path / "partial", seed=1, sizes={k: 1 for k in SIZES}, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_npz_writer_uses_fixed_timestamps(tmp_path):
    dataset._write_npz(tmp_path / "x.npz", {"a": np.arange(3)})
    with zipfile.ZipFile(tmp_path / "x.npz") as zf:
        assert [i.date_time for i in zf.infolist()] == [(1980, 1, 1, 0, 0, 0)]


def test_eval_margin_is_documented_and_sane():
    assert task.EVAL_MARGIN == 2 and "EVAL_MARGIN" in dataset.__doc__


def test_show_units_draws_a_png_and_rejects_an_empty_selection(tmp_path):
    from jmandril.envs.spriteworld import show

    out = tmp_path / "units.png"
    show.show_units(out, {"a": [(0, "first"), (72, "small")], "b": [(3, "")]})
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="at least one unit"):
        show.show_units(tmp_path / "none.png", {"a": []})
    assert not (tmp_path / "none.png").exists()


def _reference_terrain(rng, height=20, width=20, sharpness=0.9):
    """The plain form of generate_terrain's traversal (numpy arrays, rng.choice)."""
    import collections

    T = terrain
    dirt_pref = T._category_field(rng, height, width)
    tiles = np.full((height, width), -1)
    start = (int(rng.integers(height)), int(rng.integers(width)))
    tiles[start] = rng.integers(T.NUM_TILES)
    queue = collections.deque([start])
    while queue:
        y, x = queue.popleft()
        for k in rng.permutation(4):
            dy, dx = T._STEP[T.SIDES[k]]
            ny, nx = y + dy, x + dx
            if not (0 <= ny < height and 0 <= nx < width) or tiles[ny, nx] >= 0:
                continue
            ok = np.ones(T.NUM_TILES, bool)
            for side in T.SIDES:
                ey, ex = ny + T._STEP[side][0], nx + T._STEP[side][1]
                if 0 <= ey < height and 0 <= ex < width and tiles[ey, ex] >= 0:
                    ok &= T.ALLOWED[T._OPPOSITE[side]][tiles[ey, ex]]
            want_dirt = dirt_pref[ny, nx] > 0.5
            weights = np.where((T.TILE_CATEGORY == T.DIRT) == want_dirt, sharpness,
                               1 - sharpness)
            weights = weights * np.where(np.arange(T.NUM_TILES) == tiles[y, x], 4.0, 1.0)
            crossing = (T.TILE_CATEGORY[tiles[y, x]] == T.DIRT) != want_dirt
            weights[T._VERGE] = sharpness if crossing else 0.05
            weights = weights * ok
            tiles[ny, nx] = rng.choice(T.NUM_TILES, p=weights / weights.sum())
            queue.append((ny, nx))
    return tiles


def test_the_fast_terrain_draw_is_exactly_rng_choice():
    # Same maps and the same generator state after, so data sets keep their bytes.
    for seed in range(30):
        fast, plain = np.random.default_rng(seed), np.random.default_rng(seed)
        np.testing.assert_array_equal(terrain.generate_terrain(fast), _reference_terrain(plain))
        assert fast.bit_generator.state == plain.bit_generator.state, seed


def test_generation_shows_a_bar_for_the_expert_planning_and_each_splits_own_time(
        tmp_path, capsys):
    sizes = {"meta_train": 2, "meta_val": 1, "test_new_positions": 1, "test_new_sprites": 1}
    sw.generate(tmp_path / "d", seed=3, sizes=sizes, num_demos=2, progress=True)
    out, err = capsys.readouterr()
    assert "planning the experts, drawing their demos" in err  # the long batched call
    assert "experts planned, demos drawn" in err  # its bar kept, marked done
    lines = [line for line in out.splitlines() if "tasks in" in line]
    assert [line.split(":")[0].strip() for line in lines] == list(sizes)
    assert lines[0].strip().startswith("meta_train: 2 tasks in ")


def test_the_data_picture_has_colourbars_a_goal_legend_and_each_demos_start(
        tmp_path, monkeypatch):
    from jmandril.envs.spriteworld import show

    sizes = {"meta_train": 2, "meta_val": 2, "test_new_positions": 1, "test_new_sprites": 1}
    sw.generate(tmp_path / "d", seed=3, sizes=sizes, num_demos=4, progress=False)
    figs = []
    monkeypatch.setattr(show, "_save", lambda fig, out: figs.append(fig))
    show.show_dataset(tmp_path / "d", tmp_path / "x.png")  # --tasks: all 2 the split holds
    (fig,) = figs
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels.count("cost per step") == 2 and labels.count("expected visits") == 2
    legends = [[t.get_text() for t in ax.get_legend().get_texts()]
               for ax in fig.axes if ax.get_legend() is not None]
    assert legends.count(["goal"]) == 2 and legends.count(["start"]) == 2
