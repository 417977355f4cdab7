import json

import chex
import jax
import numpy as np
import pytest

from jmandril.envs.houses import classes as C
from jmandril.envs.houses import dataset, layout, render, task


def _corridor_house():
    """A 7 x 7 house with walls around, a wall line at row 3 with a door at (3, 3)."""
    cls = np.full((7, 7), C.WALL, np.uint8)
    cls[1:3, 1:6] = C.VOID
    cls[4:6, 1:6] = C.VOID
    cls[3, 3] = C.DOOR
    room = np.full((7, 7), -1, np.int8)
    room[1:3, 1:6] = 0
    room[4:6, 1:6] = 1
    return layout.House(cls=cls, room=room, room_types=np.array([0, 1], np.int8))


@pytest.fixture(scope="module")
def house():
    return layout.generate_house(np.random.default_rng(0), 12)


def test_there_are_61_classes_in_one_table():
    assert C.NUM_CLASSES == 61 and len(set(C.NAMES)) == 61
    assert C.table().count("\n") == 61 + 1
    assert C.NAMES[C.FLOOR] == "floor" and C.VOID == C.FLOOR  # one floor class, no room types
    assert C.class_of("door") == C.DOOR
    with pytest.raises(ValueError, match="unknown Houses class"):
        C.class_of("spaceship")


def test_a_wall_straight_ahead_fills_the_middle_columns_of_the_forward_view():
    h = _corridor_house()
    views = render.render_views(h)
    chex.assert_shape(views, (49, 4, render.ROWS, render.COLS))
    assert views.dtype == np.uint8
    north_at_1_1 = views[1 * 7 + 1, 0]  # facing N into the border wall, half a cell away
    assert (north_at_1_1[:, 12:20] == C.WALL).all()


def test_a_door_shows_as_a_door_and_every_room_has_the_same_floor():
    h = _corridor_house()  # a kitchen above a bedroom
    views = render.render_views(h)
    south_at_2_3 = views[2 * 7 + 3, 2]  # facing S at the door cell (3, 3)
    assert (south_at_2_3[:, 12:20] == C.DOOR).all()
    west_at_1_5 = views[1 * 7 + 5, 3]  # facing W down the kitchen
    assert (west_at_1_5[-1, 12:20] == C.FLOOR).all()
    assert (west_at_1_5[0, 12:20] == C.CEILING).all()  # the far wall leaves ceiling above
    # House3D's semantic rendering has one floor class: the bedroom's floor looks the
    # same, so a room's type shows only through its furniture.
    assert (views[5 * 7 + 5, 3][-1, 12:20] == C.FLOOR).all()


def test_turning_right_rotates_the_panorama_by_one_view(house):
    pano = render.panoramas(render.render_views(house))
    height, width = house.shape
    chex.assert_shape(pano, (4 * height * width, 4, render.ROWS, render.COLS))
    table = task.next_state_table(house)
    for pose in np.flatnonzero(np.repeat(house.free.ravel(), 4))[:40]:
        right = table[pose, task.RIGHT]
        np.testing.assert_array_equal(pano[right], np.roll(pano[pose], -1, axis=0))


def test_every_free_pose_is_reachable_and_picking_holds_the_category(house):
    table = task.next_state_table(house)
    chex.assert_shape(table, (task.num_states(house), 5))
    free_poses = np.flatnonzero(np.repeat(house.free.ravel(), 4))
    reach = np.zeros(table.shape[0], bool)
    reach[free_poses[0]] = True
    for _ in range(4 * table.shape[0]):
        new = reach.copy()
        new[table[reach].ravel()] = True
        if (new == reach).all():
            break
        reach = new
    assert reach[free_poses].all()  # every free pose, empty-handed
    present = [c for c in np.unique(house.cls) if c >= C.OBJECT_BASE
               and (c - C.OBJECT_BASE) in C.PICKABLE]
    poses = 4 * house.shape[0] * house.shape[1]
    for c in present:  # and holding each pickable category in the house
        layer = C.PICKABLE.index(c - C.OBJECT_BASE) + 1
        assert reach[layer * poses + free_poses].any()
    assert not reach[~np.concatenate([np.repeat(house.free.ravel(), 4)] * task.NUM_HELD)].any()


def test_the_expert_succeeds_on_at_least_95_percent_of_tasks_and_demos_are_valid():
    rng = np.random.default_rng(1)
    rates = []
    for _ in range(2):
        h = layout.generate_house(rng, 12)
        table = task.next_state_table(h)
        for _ in range(4):
            env = task.draw_environment(rng, h)
            chex.assert_shape([env.init, env.success], [(table.shape[0],)] * 2)
            rates.append(env.expert_success)
    assert np.mean(rates) >= 0.95, rates
    mdp = task.house_mdp(h, env.init)
    states, actions = task.sample_demos(jax.random.key(0), mdp, env.log_policy, 5)
    chex.assert_shape([states, actions], [(5, task.HORIZON + 1), (5, task.HORIZON)])
    np.testing.assert_array_equal(np.asarray(states[:, 1:]),
                                  table[np.asarray(states[:, :-1]), np.asarray(actions)])
    # Success states are not absorbing: from them the moves still go elsewhere.
    at_goal = np.flatnonzero(env.success)
    assert (table[at_goal, task.FORWARD] != at_goal).any()


@pytest.fixture(scope="module")
def houses_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("houses") / "small"
    dataset.generate(root, seed=3, preset="small", progress=False)
    return root


def test_the_same_seed_gives_identical_bytes(houses_data, tmp_path):
    again = tmp_path / "again"
    dataset.generate(again, seed=3, preset="small", progress=False)
    for name in ("houses.npz", "train.npz", "test.npz", "unseen.npz", "manifest.json"):
        assert (houses_data / name).read_bytes() == (again / name).read_bytes(), name
    with pytest.raises(FileExistsError):
        dataset.generate(again, seed=3, preset="small", progress=False)


def test_splits_have_the_preset_sizes_unseen_houses_stay_unseen_and_the_expert_succeeds(
        houses_data):
    houses = dataset.load_houses(houses_data)
    chex.assert_shape(houses["panorama"], (9, 4 * 144, 4, render.ROWS, render.COLS))
    preset = dataset.PRESETS["small"]
    sizes, val_envs = preset["sizes"], preset["val_envs"]
    assert houses["val"].sum() == preset["val_houses"]
    assert not (houses["val"] & houses["unseen"]).any()
    picks = 0
    for split in dataset.SPLITS:
        data = dataset.load_split(houses_data, split)
        assert data.num_envs == sizes[split]
        unseen = houses["unseen"][data.house]
        assert unseen.all() if split == "unseen" else not unseen.any()
        # Validation houses: the train split's last val_envs environments, and only they.
        in_val = houses["val"][data.house]
        if split == "train":
            last = np.arange(data.num_envs) >= data.num_envs - val_envs
            np.testing.assert_array_equal(in_val, last)
        else:
            assert not in_val.any()
        assert data.expert_success.mean() >= 0.95, (split, data.expert_success)
        picks += int((data.kind == task.PICK_TO_ROOM).sum())
        # Demos follow the house's dynamics and start where the start distribution is.
        for i in range(data.num_envs):
            table = task.next_state_table(dataset.house_at(houses, int(data.house[i])))
            s, a = data.demo_states[i].astype(np.int64), data.demo_actions[i].astype(np.int64)
            np.testing.assert_array_equal(s[:, 1:], table[s[:, :-1], a])
            assert (data.init[i][s[:, 0]] > 0).all()
    assert picks == dataset.PRESETS["small"]["pick"]


def test_bad_data_sets_get_clear_errors(houses_data, tmp_path, rejects_mutated_manifests):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(houses_data, bad)
    with open(bad / "train.npz", "r+b") as f:
        f.seek(1000)
        f.write(b"garbage")
    with pytest.raises(dataset.DataError, match="checksum"):
        dataset.load_split(bad, "train")
    (bad / "manifest.json").write_text('{"format": "jmandril-houses", "version": 0}')
    with pytest.raises(dataset.DataError, match="version 0"):
        dataset.load_houses(bad)
    # Valid JSON of the wrong shape: each named by its field, also through the CLI.
    manifest = json.loads((houses_data / "manifest.json").read_text())
    shapes = {
        "splits is missing": lambda m: m.pop("splits"),
        "splits must be dict": lambda m: m.update(splits=[]),
        r"splits.train.num_envs is missing": lambda m: m["splits"]["train"].pop("num_envs"),
        "files must be dict": lambda m: m.update(files=None),
        "house_size must be int": lambda m: m.update(house_size=12.0),
    }
    from jmandril import cli

    rejects_mutated_manifests(bad, manifest, shapes, lambda r: dataset.load_split(r, "train"))
    assert cli.main(["show", "houses", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
    with pytest.raises(dataset.DataError, match="not a Houses data set"):
        dataset.load_split(tmp_path, "train")
    with pytest.raises(dataset.DataError, match="unknown split"):
        dataset.load_split(houses_data, "validation")


def test_show_draws_a_map_and_a_panorama(houses_data, tmp_path):
    from jmandril.envs.houses import show

    out = tmp_path / "env.png"
    show.show_environment(houses_data, out, split="unseen", env=1)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="env 99"):
        show.show_environment(houses_data, out, split="unseen", env=99)
    for state in (-1, 99_999_999):  # -1 is not "the last state"
        with pytest.raises(ValueError, match=rf"--state must lie in \[0, \d+\) .* got {state}"):
            show.show_environment(houses_data, out, split="unseen", env=1, state=state)


def test_v4_houses_repeat_room_types_have_corridors_and_object_goals_have_distractors():
    rng = np.random.default_rng(4)
    houses = [layout.generate_house(rng, 12) for _ in range(20)]
    hallway = C.ROOM_TYPES.index("hallway")
    # Corridors: one-cell-wide hallways; repeated types: "the bedroom" is ambiguous.
    widths = [min(np.ptp(np.nonzero(h.room == r)[0]), np.ptp(np.nonzero(h.room == r)[1])) + 1
              for h in houses for r in np.flatnonzero(h.room_types == hallway)]
    assert widths and set(widths) == {1}
    assert any(np.bincount(h.room_types[h.room_types != hallway]).max() >= 2 for h in houses)
    assert np.mean([len(h.room_types) for h in houses]) >= 4.5
    group = lambda c: C.OBJECTS[c - C.OBJECT_BASE].group  # noqa: E731
    paired = 0
    for h in houses:
        present = {int(c) for c in np.unique(h.cls[h.cls >= C.OBJECT_BASE])}
        spec = task.sample_task(rng, h, pick=bool(task.pickable_in(h)))
        if spec.kind == task.NAV_ROOM:
            continue
        others = present - {spec.obj}
        has = any(group(o) == group(spec.obj) for o in others)
        # A distractor of the target's group whenever the house holds one for any object.
        could = any(any(group(o) == group(c) for o in present - {c}) for c in present
                    if spec.kind != task.PICK_TO_ROOM or c - C.OBJECT_BASE in C.PICKABLE)
        assert has or not could
        paired += has
    assert paired >= 10


def test_starts_spread_over_the_house_off_the_goal(house):
    spec = task.sample_task(np.random.default_rng(2), house, pick=False)
    success = task.success_states(house, spec)
    init = task.uniform_start(house, success)
    free_empty = np.zeros_like(success)
    free_empty[:4 * house.free.size] = np.repeat(house.free.ravel(), 4)
    support = free_empty & ~success
    np.testing.assert_allclose(init[support], 1.0 / support.sum())
    assert init[~support].sum() == 0.0
