"""The world's rules on small hand-drawn maps (docs/design.md §3): actions, transformations, rewards, the
enemy's life cycle, the step limit, auto-reset and bad actions. Maps use `ansi.parse_layout`'s characters:
@ agent, # block, ~ water, . empty, and one letter per object (c cow, E enemy, m milk, ...)."""
from __future__ import annotations

import numpy as np
import pytest

from hcrl_ros.world.ansi import OBJECT_CHARS, parse_layout
from hcrl_ros.world.generation import Episodes
from hcrl_ros.world.objects import (
    ACTIONS, AGENT_CHANNEL, BLOCK_CHANNEL, ENEMY, FIRST_OBJECT_CHANNEL, GRID_SIZE as G, NUM_CHANNELS, NUM_OBJECTS,
    OBJECT_ID, OBJECTS, TRANSFORMS, WATER_CHANNEL,
)
from hcrl_ros.world.world import BatchedWorld, WorldConfig

COW, MILK = OBJECT_ID["cow"], OBJECT_ID["milk"]
DIRS = {"north": (-1, 0), "south": (1, 0), "west": (0, -1), "east": (0, 1)}
OPEN5 = [".....", ".....", "..@..", ".....", "....."]


def make(layout, instructions="Visit heart", agent=None, water=(), num_envs=1, **cfg):
    """A world whose rows all start the hand-drawn episode; no enemy appears unless asked for.
    The default instruction (a heart that is not there) keeps the episode running."""
    cfg.setdefault("enemy_appear_prob", 0.0)
    world = BatchedWorld(num_envs, WorldConfig(**cfg), seed=0)
    world.load_episodes(tile(parse_layout(layout, instructions, agent=agent, water=water), num_envs))
    return world


def tile(ep: Episodes, n: int) -> Episodes:
    return Episodes(**{k: np.repeat(v, n, axis=0) for k, v in vars(ep).items()})


def step(world, *names):
    """Step with the named actions (one per row; a single name applies to every row)."""
    if len(names) == 1:
        names = names * world.num_envs
    return world.step(np.array([ACTIONS.index(n) for n in names]))


def expected_obs(world) -> np.ndarray:
    """The observation recomputed from scratch from the world's state."""
    b = world.num_envs
    obs = np.zeros((b, NUM_CHANNELS, G, G), dtype=np.uint8)
    obs[np.arange(b), AGENT_CHANNEL, world.agent[:, 0], world.agent[:, 1]] = 1
    obs[:, BLOCK_CHANNEL] = world.block
    obs[:, WATER_CHANNEL] = world.water
    for o in range(NUM_OBJECTS):
        obs[:, FIRST_OBJECT_CHANNEL + o] = world.objects == o
    return obs


def at(world, r, c, row=0) -> int:
    return int(world.objects[row, r, c])


# ---------------------------------------------------------------- moves
@pytest.mark.parametrize("direction", list(DIRS))
def test_move_each_direction(direction):
    w = make(OPEN5)
    _, reward, done, info = step(w, f"move_{direction}")
    dr, dc = DIRS[direction]
    assert tuple(w.agent[0]) == (2 + dr, 2 + dc)
    assert reward[0] == pytest.approx(-0.1) and not done[0]
    assert w.obs[0, AGENT_CHANNEL].sum() == 1 and w.obs[0, AGENT_CHANNEL, 2 + dr, 2 + dc] == 1
    np.testing.assert_array_equal(w.obs, expected_obs(w))


@pytest.mark.parametrize("direction", list(DIRS))
def test_block_stops_movement(direction):
    w = make([".....", "..#..", ".#@#.", "..#..", "....."])
    before = w.obs.copy()
    _, reward, _, _ = step(w, f"move_{direction}")
    assert tuple(w.agent[0]) == (2, 2)
    assert reward[0] == pytest.approx(-0.1)
    np.testing.assert_array_equal(w.obs, before)


@pytest.mark.parametrize("layout,agent_at,directions", [
    (["@..", "...", "..."], (0, 0), ("north", "west")),              # the grid's own edge
    (["...", "...", "..@"], (2, 2), ("south", "east")),              # a 3 x 3 map: outside it are blocks
    (["." * G] * (G - 1) + ["." * (G - 1) + "@"], (G - 1, G - 1), ("south", "east")),  # 10 x 10 corner
])
def test_map_edge_stops_movement(layout, agent_at, directions):
    w = make(layout)
    assert tuple(w.agent[0]) == agent_at
    for d in directions:
        step(w, f"move_{d}")
        assert tuple(w.agent[0]) == agent_at
    np.testing.assert_array_equal(w.obs, expected_obs(w))


def test_cells_outside_a_small_map_are_blocks():
    w = make(["@..", "...", "..."])
    assert w.map_size[0] == 3
    outside = np.ones((G, G), dtype=bool)
    outside[:3, :3] = False
    assert w.obs[0, BLOCK_CHANNEL][outside].all() and not w.obs[0, BLOCK_CHANNEL][~outside].any()


def test_water_is_passable_at_a_penalty():
    w = make(["@~~.", "....", "....", "...."])
    _, reward, _, _ = step(w, "move_east")          # land -> water
    assert tuple(w.agent[0]) == (0, 1) and reward[0] == pytest.approx(-0.4)
    assert w.obs[0, WATER_CHANNEL, 0, 1] == 1 and w.obs[0, AGENT_CHANNEL, 0, 1] == 1
    _, reward, _, _ = step(w, "no_op")              # staying in water costs nothing extra
    assert reward[0] == pytest.approx(-0.1)
    _, reward, _, _ = step(w, "move_east")          # water -> water
    assert reward[0] == pytest.approx(-0.4)
    _, reward, _, _ = step(w, "move_east")          # water -> land
    assert tuple(w.agent[0]) == (0, 3) and reward[0] == pytest.approx(-0.1)
    _, reward, _, _ = step(w, "move_north")         # bumping the edge is not entering anything
    assert reward[0] == pytest.approx(-0.1)


def test_agent_may_stand_on_an_object():
    w = make(["@c..", "....", "....", "...."])
    _, _, _, info = step(w, "move_east")
    assert tuple(w.agent[0]) == (0, 1) and at(w, 0, 1) == COW
    assert info.visited[0] == COW
    assert w.obs[0, AGENT_CHANNEL, 0, 1] == 1 and w.obs[0, FIRST_OBJECT_CHANNEL + COW, 0, 1] == 1
    _, _, _, info = step(w, "move_east")
    assert info.visited[0] == -1 and at(w, 0, 1) == COW


# ---------------------------------------------------------------- pick up / transform
@pytest.mark.parametrize("direction", list(DIRS))
@pytest.mark.parametrize("verb", ["pick_up", "transform"])
def test_act_on_the_adjacent_cell_in_each_direction(verb, direction):
    # A cow on every side; only the one in the chosen direction is affected.
    w = make([".....", "..c..", ".c@c.", "..c..", "....."])
    _, reward, _, info = step(w, f"{verb}_{direction}")
    dr, dc = DIRS[direction]
    assert at(w, 2 + dr, 2 + dc) == (-1 if verb == "pick_up" else MILK)
    for other, (r, c) in DIRS.items():
        if other != direction:
            assert at(w, 2 + r, 2 + c) == COW
    assert (info.picked[0], info.transformed[0]) == ((COW, -1) if verb == "pick_up" else (-1, COW))
    assert reward[0] == pytest.approx(-0.1)
    assert w.counts[0, COW] == 3 and w.counts[0, MILK] == (1 if verb == "transform" else 0)
    np.testing.assert_array_equal(w.obs, expected_obs(w))


@pytest.mark.parametrize("name", OBJECTS)
def test_every_transformation(name):
    w = make(["@" + OBJECT_CHARS[name] + "..", "....", "....", "...."])
    _, reward, _, info = step(w, "transform_east")
    result = TRANSFORMS.get(name)
    assert at(w, 0, 1) == (OBJECT_ID[result] if result else -1), f"{name} -> {result or 'nothing'}"
    assert info.transformed[0] == OBJECT_ID[name] and info.picked[0] == -1
    assert reward[0] == pytest.approx(0.8 if name == "enemy" else -0.1)
    np.testing.assert_array_equal(w.obs, expected_obs(w))


def test_transform_table_as_specified():
    assert TRANSFORMS == {"cow": "milk", "pig": "pork", "tree": "wood", "rock": "stone", "duck": "egg",
                          "box": "diamond"}
    disappearing = [o for o in OBJECTS if o not in TRANSFORMS]
    assert disappearing == ["enemy", "candy", "diamond", "milk", "pork", "wood", "egg", "heart", "stone"]


@pytest.mark.parametrize("name", OBJECTS)
def test_every_object_can_be_picked_up(name):
    w = make(["@...", OBJECT_CHARS[name] + "...", "....", "...."])
    _, reward, _, info = step(w, "pick_up_south")
    assert at(w, 1, 0) == -1 and info.picked[0] == OBJECT_ID[name] and info.transformed[0] == -1
    assert reward[0] == pytest.approx(-0.1)  # picking up the enemy earns nothing
    assert w.counts[0].sum() == 0
    if name == "enemy":
        assert w.enemy_age[0] == -1


@pytest.mark.parametrize("action", [a for a in ACTIONS if a.startswith(("pick_up", "transform"))] + ["no_op"])
def test_acting_on_empty_cells_blocks_and_the_edge_does_nothing(action):
    # North: the grid edge; west: a block; south: empty; east: water. The cow is two cells away.
    w = make(["#@~c", "....", "....", "...."])
    before = (w.obs.copy(), w.objects.copy())
    _, reward, _, info = step(w, action)
    np.testing.assert_array_equal(w.obs, before[0])
    np.testing.assert_array_equal(w.objects, before[1])
    assert info.picked[0] == -1 and info.transformed[0] == -1 and reward[0] == pytest.approx(-0.1)


def test_cannot_act_on_the_object_under_the_agent():
    w = make(["....", ".c..", "....", "...."], agent=(1, 1))
    for a in [a for a in ACTIONS if a.startswith(("pick_up", "transform"))]:
        _, _, _, info = step(w, a)
        assert info.picked[0] == -1 and info.transformed[0] == -1
    assert at(w, 1, 1) == COW


# ---------------------------------------------------------------- rewards
def test_list_done_reward_and_episode_end():
    w = make(["@c..", "....", "....", "...."], "Visit cow")
    _, reward, done, info = step(w, "move_east")
    assert reward[0] == pytest.approx(-0.1 + 1.0)
    assert done[0] and info.success[0] and not info.timeout[0]
    assert info.episode_return[0] == pytest.approx(0.9) and info.steps[0] == 1


def test_finishing_on_water_earns_both():
    w = make(["@c..", "....", "....", "...."], "Visit cow", water=[(0, 1)])
    _, reward, done, info = step(w, "move_east")
    assert done[0] and reward[0] == pytest.approx(-0.1 - 0.3 + 1.0)


def test_enemy_transform_reward_mid_list():
    w = make(["@E..", "....", "....", "...."], "Visit heart")
    _, reward, done, _ = step(w, "transform_east")
    assert reward[0] == pytest.approx(-0.1 + 0.9) and not done[0]
    assert w.enemy_age[0] == -1 and w.counts[0, ENEMY] == 0


def test_episode_return_accumulates():
    w = make(["@~c.", "....", "....", "...."], "Visit cow")
    rewards = []
    for _ in range(2):
        _, r, done, info = step(w, "move_east")
        rewards.append(r[0])
    assert done[0] and info.episode_return[0] == pytest.approx(sum(rewards)) == pytest.approx(-0.4 + 0.9)


# ---------------------------------------------------------------- the enemy
def enemy_cells(world, row=0):
    return [tuple(x) for x in np.argwhere(world.objects[row] == ENEMY)]


def test_enemy_appears_on_a_random_empty_cell():
    layout = ["@~c.", "~c~.", "#...", "...."]
    w = make(layout, num_envs=200, enemy_appear_prob=1.0)
    free = (~w.block[0] & ~w.water[0] & (w.objects[0] < 0))
    free[0, 0] = False
    step(w, "no_op")
    cells = set()
    for row in range(w.num_envs):
        (cell,) = enemy_cells(w, row)
        assert free[cell], cell
        assert tuple(w.enemy_pos[row]) == cell and w.enemy_age[row] == 0
        cells.add(cell)
    assert len(cells) == free.sum()  # every empty cell gets chosen sometimes
    np.testing.assert_array_equal(w.obs, expected_obs(w))


def test_at_most_one_enemy_and_lifetime_cycle():
    w = make(OPEN5, enemy_appear_prob=1.0, enemy_lifetime=3)
    ages = []
    for _ in range(9):
        step(w, "no_op")
        assert len(enemy_cells(w)) == 1
        ages.append(int(w.enemy_age[0]))
    # Appears at age 0, vanishes at its lifetime; with probability 1 the next one appears in that step.
    assert ages == [0, 1, 2] * 3


@pytest.mark.parametrize("lifetime", [10, 3])
def test_enemy_vanishes_after_its_lifetime(lifetime):
    w = make(["@.....", "......", "......", "...E..", "......", "......"], enemy_lifetime=lifetime)
    for t in range(1, lifetime + 2):
        step(w, "no_op")
        assert len(enemy_cells(w)) == (1 if t < lifetime else 0), t
    assert w.enemy_age[0] == -1


def test_enemy_moves_to_a_random_free_neighbour_every_step():
    # Free neighbours of the enemy at (2, 2): north (water is free for it) and east; west is a cow,
    # south a block.
    w = make(["@....", ".....", ".cE..", "..#..", "....."], water=[(1, 2)], num_envs=300)
    step(w, "no_op")
    dest = {tuple(w.enemy_pos[row]) for row in range(w.num_envs)}
    assert dest == {(1, 2), (2, 3)}
    np.testing.assert_array_equal(w.obs, expected_obs(w))
    w = make(["@......", ".......", ".......", "...E...", ".......", ".......", "......."])
    pos = enemy_cells(w)[0]
    for _ in range(9):
        step(w, "no_op")
        (new,) = enemy_cells(w)
        assert abs(new[0] - pos[0]) + abs(new[1] - pos[1]) == 1
        assert tuple(w.enemy_pos[0]) == new
        pos = new


def test_hemmed_in_enemy_stays():
    w = make(["@....", "..c..", ".#E#.", "..c..", "....."])
    for _ in range(3):
        step(w, "no_op")
        assert enemy_cells(w) == [(2, 2)]


def test_enemy_does_not_step_onto_the_agent():
    # The enemy's only free neighbour is the agent's cell.
    w = make(["#@#..", "#E#..", "###..", ".....", "....."])
    for _ in range(3):
        step(w, "no_op")
        assert enemy_cells(w) == [(1, 1)]


def test_caught_enemy_does_not_move():
    w = make(["@E...", ".....", ".....", ".....", "....."], enemy_lifetime=50)
    _, _, _, info = step(w, "move_east")
    assert tuple(w.agent[0]) == (0, 1) and enemy_cells(w) == [(0, 1)] and info.visited[0] == ENEMY
    for _ in range(5):
        _, _, _, info = step(w, "no_op")
        assert enemy_cells(w) == [(0, 1)] and info.visited[0] == ENEMY
    step(w, "move_south")  # the agent leaves: the enemy is free again
    assert enemy_cells(w) != [(0, 1)] and len(enemy_cells(w)) == 1


# ---------------------------------------------------------------- step limit, auto-reset, StepInfo
def test_step_limit_is_a_timeout_not_a_success():
    w = make(OPEN5, "Visit heart", max_steps=5)
    for t in range(1, 5):
        _, _, done, info = step(w, "no_op")
        assert not done[0] and info.steps[0] == t
    _, reward, done, info = step(w, "no_op")
    assert done[0] and info.timeout[0] and not info.success[0]
    assert reward[0] == pytest.approx(-0.1) and info.steps[0] == 5 and info.episode_return[0] == pytest.approx(-0.5)


def test_success_on_the_last_allowed_step_is_a_success():
    w = make(["@.c..", ".....", ".....", ".....", "....."], "Visit cow", max_steps=2)
    step(w, "move_east")
    _, reward, done, info = step(w, "move_east")
    assert done[0] and info.success[0] and not info.timeout[0] and reward[0] == pytest.approx(0.9)


def test_auto_reset_and_step_info():
    w = make(["@c..", "....", "....", "...."], "Visit cow", num_envs=2)
    _, _, done, info = step(w, "no_op")
    assert not done.any() and info.terminal_observation is None
    _, _, done, info = step(w, "move_east", "no_op")
    assert done.tolist() == [True, False]
    assert info.success.tolist() == [True, False] and info.steps.tolist() == [2, 2]
    assert info.instructions_completed.tolist() == [1, 0] and info.num_instructions.tolist() == [1, 1]
    assert info.episode_return[0] == pytest.approx(0.8)
    term = info.terminal_observation
    assert term.shape == (2, NUM_CHANNELS, G, G) and term.dtype == np.uint8
    assert term[0, AGENT_CHANNEL, 0, 1] == 1 and term[0, FIRST_OBJECT_CHANNEL + COW, 0, 1] == 1
    # Row 0 now holds a fresh generated episode; row 1 is untouched.
    assert w.episode_id.tolist() == [2, 1] and w.steps.tolist() == [0, 2] and w.current_instruction[0] == 0
    assert w.episode_return[0] == 0.0
    assert tuple(w.agent[1]) == (0, 0)
    np.testing.assert_array_equal(w.obs, expected_obs(w))
    # The terminal frame is only defined at done rows; it must not alias the live observation buffer.
    assert term is not w.obs and not np.shares_memory(term, w.obs)


def test_step_returns_types():
    w = make(OPEN5)
    obs, reward, done, info = step(w, "no_op")
    assert obs is w.obs and obs.dtype == np.uint8 and obs.shape == (1, NUM_CHANNELS, G, G)
    assert reward.dtype == np.float32 and done.dtype == bool


# ---------------------------------------------------------------- bad actions
@pytest.mark.parametrize("actions,match", [
    ([13], "13"), ([-1], "-1"), ([99], "99"),
    ([[1]], r"shape \(1, 1\)"), ([1, 2], r"shape \(2,\)"), (3, r"shape \(\)"),
    ([1.0], r"float64 \(first value 1\.0\)"), (np.array([2.5], dtype=np.float32), r"float32.*2\.5"),
    ([True], "bool"), (["move_north"], "move_north"),
])
def test_bad_actions_raise_naming_the_value(actions, match):
    w = make(OPEN5)
    with pytest.raises(ValueError, match=match):
        w.step(actions)


def test_load_episodes_checks():
    w = BatchedWorld(2, WorldConfig(), seed=0)
    ep = parse_layout(OPEN5, "Visit cow")
    with pytest.raises(ValueError, match="1 episodes for 2 rows"):
        w.load_episodes(ep)
    w.reset()
    w.load_episodes(ep, rows=[1])
    assert tuple(w.agent[1]) == (2, 2) and w.instruction_list(1)[0].text == "Visit cow"
    with pytest.raises(ValueError, match="distinct"):
        w.load_episodes(tile(ep, 2), rows=[1, 1])
    two = parse_layout(["@E.", "...", "..."], "Visit cow")
    two.objects[0, 2, 2] = ENEMY
    with pytest.raises(ValueError, match="one enemy"):
        w.load_episodes(two, rows=[0])


def test_parse_layout_errors():
    with pytest.raises(ValueError, match="unknown character 'Z'"):
        parse_layout(["@Z"], "Visit cow")
    with pytest.raises(ValueError, match="exactly one agent"):
        parse_layout(["..", ".."], "Visit cow")
    with pytest.raises(ValueError, match="unknown object 'unicorn'"):
        parse_layout(["@."], "Visit unicorn")
