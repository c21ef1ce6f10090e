"""The hand-coded experts: optimal subtask actions (against a reference Dijkstra), events recovered from
observations, the termination oracle, and the Shortest-Path / Near-Optimal list experts, batched."""
from __future__ import annotations

import heapq

import numpy as np
import pytest

from hcrl_ros.world.ansi import parse_layout
from hcrl_ros.world.experts import (
    ExpertAgent, blocked_moves, cost_to_go, detour_states, events_from_observations, scripted_subtasks,
    subtask_expert,
)
from hcrl_ros.world.objects import (
    ACTIONS, DIRECTION_OFFSETS, ENEMY, FIRST_MOVE, FIRST_PICK_UP, FIRST_TRANSFORM, GRID_SIZE as G, NO_OP,
    NUM_ACTIONS, NUM_OBJECTS, OBJECT_ID, PICK_UP, TRANSFORM, VISIT,
)
from hcrl_ros.world.tasks import ALL_SUBTASKS
from hcrl_ros.world.world import BatchedWorld, WorldConfig, subtask_done

COW = OBJECT_ID["cow"]
A = {name: i for i, name in enumerate(ACTIONS)}
NON_ENEMY_SUBTASKS = tuple(s for s in ALL_SUBTASKS if s[1] != ENEMY)


def make(layout, instructions="Visit heart", agent=None, water=(), **cfg):
    cfg.setdefault("enemy_appear_prob", 0.0)
    world = BatchedWorld(1, WorldConfig(**cfg), seed=0)
    world.load_episodes(parse_layout(layout, instructions, agent=agent, water=water))
    return world


def optimal_names(obs, verb, obj):
    action, mask = subtask_expert(obs, np.array([verb]), np.array([obj]))
    assert mask[0, action[0]]
    return {ACTIONS[i] for i in np.flatnonzero(mask[0])}


# ---------------------------------------------------------------- reference
def dijkstra(block, water, goal):
    """Least cost to reach a goal cell from every cell; entering water costs 4 (1 step + 0.3/0.1)."""
    dist = np.full((G, G), np.inf)
    heap = []
    for r, c in np.argwhere(goal & ~block):
        dist[r, c] = 0
        heap.append((0, int(r), int(c)))
    heapq.heapify(heap)
    while heap:
        d, r, c = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        enter = 4 if water[r, c] else 1  # cost of stepping from a neighbour into (r, c)
        for dr, dc in DIRECTION_OFFSETS:
            u = (r + dr, c + dc)
            if 0 <= u[0] < G and 0 <= u[1] < G and not block[u] and d + enter < dist[u]:
                dist[u] = d + enter
                heapq.heappush(heap, (d + enter, *u))
    return dist


def adjacent(mask):
    out = np.zeros_like(mask)
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def test_cost_to_go_matches_dijkstra():
    w = BatchedWorld(40, WorldConfig(map_sizes=(7, 10), block_density=(0.1, 0.3), water_density=(0.1, 0.3)),
                     seed=5)
    w.reset()
    goal = w.objects == COW
    goal[:, 0, 0] = True
    dist = cost_to_go(w.block, w.water, goal)
    for i in range(w.num_envs):
        ref = dijkstra(w.block[i], w.water[i], goal[i])
        np.testing.assert_array_equal(np.where(np.isinf(ref), -1, ref), np.where(dist[i] >= 10**8, -1, dist[i]))


def test_subtask_expert_mask_is_exactly_the_optimal_actions():
    w = BatchedWorld(64, WorldConfig(subtasks=NON_ENEMY_SUBTASKS, map_sizes=(7, 8, 9, 10), water_density=(0, 0.3),
                                     enemy_appear_prob=0.0), seed=2)
    w.reset()
    rng = np.random.default_rng(0)
    checked_moves = checked_acts = 0
    for _ in range(20):
        verb, obj = w.current_subtask()
        obj = np.where(rng.random(w.num_envs) < 0.1, rng.integers(0, NUM_OBJECTS, w.num_envs), obj)
        action, mask = subtask_expert(w.obs, verb, obj)
        assert mask[np.arange(w.num_envs), action].all()
        for i in range(w.num_envs):
            target = w.objects[i] == obj[i]
            r, c = w.agent[i]
            expect = set()
            if target.any() and obj[i] != ENEMY:
                acts = verb[i] != VISIT
                dist = dijkstra(w.block[i], w.water[i], adjacent(target) if acts else target)
                if dist[r, c] == 0:
                    if acts:
                        first = FIRST_TRANSFORM if verb[i] == TRANSFORM else FIRST_PICK_UP
                        expect = {first + d for d, (dr, dc) in enumerate(DIRECTION_OFFSETS)
                                  if 0 <= r + dr < G and 0 <= c + dc < G and target[r + dr, c + dc]}
                        checked_acts += 1
                elif np.isfinite(dist[r, c]):
                    for d, (dr, dc) in enumerate(DIRECTION_OFFSETS):
                        u = (r + dr, c + dc)
                        if 0 <= u[0] < G and 0 <= u[1] < G and not w.block[i][u]:
                            if dist[u] + (4 if w.water[i][u] else 1) == dist[r, c]:
                                expect.add(FIRST_MOVE + d)
                    checked_moves += 1
            if obj[i] == ENEMY:
                continue
            assert set(np.flatnonzero(mask[i])) == (expect or {NO_OP}), (i, verb[i], obj[i])
        w.step(action)
    assert checked_moves > 200 and checked_acts > 20


def test_following_the_expert_costs_exactly_the_shortest_path():
    w = BatchedWorld(200, WorldConfig(subtasks=NON_ENEMY_SUBTASKS, map_sizes=(7, 8, 9, 10), water_density=(0, 0.3),
                                      enemy_appear_prob=0.0), seed=9, pool_size=200)
    w.reset()
    verb, obj = w.current_subtask()
    optimum = np.zeros(w.num_envs)
    for i in range(w.num_envs):
        target = w.objects[i] == obj[i]
        acts = verb[i] != VISIT
        optimum[i] = dijkstra(w.block[i], w.water[i], adjacent(target) if acts else target)[tuple(w.agent[i])] + acts
    agent = ExpertAgent("shortest-path")
    cost = np.full(w.num_envs, np.nan)
    while np.isnan(cost).any():
        _, _, done, info = w.step(agent.act(w))
        first = done & np.isnan(cost)
        assert info.success[first].all()
        cost[first] = (1 - info.episode_return[first]) / 0.1  # steps + 3 per water cell entered
    np.testing.assert_allclose(cost, optimum, atol=1e-6)


# ---------------------------------------------------------------- hand-made maps
def test_water_detour_when_cheaper():
    # Through the water: 4 + 1 = 5; around it: 4.
    w = make([".....", "@~c..", ".....", ".....", "....."])
    assert optimal_names(w.obs, VISIT, COW) == {"move_north", "move_south"}


def test_through_water_when_cheaper():
    # The water wall's only gap is far away: through it costs 5, around it 14.
    w = make(["@~c...", ".~....", ".~....", ".~....", ".~....", "......"])
    assert optimal_names(w.obs, VISIT, COW) == {"move_east"}
    assert optimal_names(w.obs, PICK_UP, COW) == {"move_east"}  # to the water cell next to the cow


def test_equal_costs_give_every_optimal_move():
    w = make(["@....", ".....", "....c", ".....", "....."])
    assert optimal_names(w.obs, VISIT, COW) == {"move_south", "move_east"}


@pytest.mark.parametrize("direction,cell", [("north", (1, 2)), ("south", (3, 2)), ("west", (2, 1)),
                                            ("east", (2, 3))])
@pytest.mark.parametrize("verb", [PICK_UP, TRANSFORM])
def test_acts_on_an_adjacent_target(verb, direction, cell):
    layout = [list(".....") for _ in range(5)]
    layout[2][2] = "@"
    layout[cell[0]][cell[1]] = "c"
    w = make(["".join(r) for r in layout])
    prefix = "pick_up" if verb == PICK_UP else "transform"
    assert optimal_names(w.obs, verb, COW) == {f"{prefix}_{direction}"}
    assert optimal_names(w.obs, VISIT, COW) == {f"move_{direction}"}


def test_no_op_when_target_absent_or_visited():
    w = make(["@....", ".....", "....."])
    for verb in (VISIT, PICK_UP, TRANSFORM):
        assert optimal_names(w.obs, verb, COW) == {"no_op"}
    w = make([".c...", ".....", "....."], agent=(0, 1))
    assert optimal_names(w.obs, VISIT, COW) == {"no_op"}


def test_standing_on_the_only_target_steps_off_then_acts():
    w = make(["#c#..", "...", "....."], "Pick up cow", agent=(0, 1), max_steps=10)
    assert optimal_names(w.obs, PICK_UP, COW) == {"move_south"}
    agent = ExpertAgent("shortest-path")
    w.step(agent.act(w))
    assert ACTIONS[agent.act(w)[0]] == "pick_up_north"
    _, reward, done, info = w.step(agent.act(w))
    assert done[0] and info.success[0]


def test_unreachable_target_gives_no_op():
    w = make(["@.#c", "..#.", "###.", "...."])
    assert optimal_names(w.obs, VISIT, COW) == {"no_op"}


# ---------------------------------------------------------------- chasing the enemy
def test_chase_waits_at_even_distance_and_moves_at_odd():
    w = make(["@....", ".....", "..E..", ".....", "....."])   # distance 4: wait for the enemy's move
    assert optimal_names(w.obs, TRANSFORM, ENEMY) == {"no_op"}
    w = make(["@....", ".....", ".E...", ".....", "....."])   # distance 3: close in
    assert optimal_names(w.obs, TRANSFORM, ENEMY) == {"move_south", "move_east"}
    w = make(["@E...", ".....", ".....", ".....", "....."])   # adjacent
    assert optimal_names(w.obs, TRANSFORM, ENEMY) == {"transform_east"}


def test_chase_does_not_wait_for_a_caught_enemy():
    w = make([".....", "..E..", ".....", ".....", "....."], "Visit heart", agent=(1, 2), enemy_lifetime=50)
    names = optimal_names(w.obs, TRANSFORM, ENEMY)
    assert names and "no_op" not in names


def test_chase_does_not_wait_for_a_hemmed_in_enemy():
    w = make(["Ec...", "c....", "..@..", ".....", "....."], enemy_lifetime=50)
    agent_actions = []
    for _ in range(6):
        a, _ = subtask_expert(w.obs, np.array([TRANSFORM]), np.array([ENEMY]))
        agent_actions.append(ACTIONS[a[0]])
        _, reward, _, info = w.step(a)
        if info.transformed[0] == ENEMY:
            break
    assert info.transformed[0] == ENEMY and "no_op" not in agent_actions


# ---------------------------------------------------------------- events and the oracle
def test_events_from_observations_agree_with_the_world():
    cfg = WorldConfig(num_instructions=(1, 2, 3, 4), map_sizes=(7, 8, 9, 10), forgiving=True,
                      enemy_appear_prob=0.3, object_density=(0.2, 0.6), max_steps=40)
    w = BatchedWorld(64, cfg, seed=1)
    w.reset()
    rng = np.random.default_rng(3)
    expert = ExpertAgent("near-optimal")
    counts = np.zeros(3, dtype=np.int64)
    for t in range(100):
        prev = w.obs.copy()
        # Half random actions (acting on everything), half the expert's (reaching and acting on targets).
        a = np.where(rng.random(w.num_envs) < 0.5, rng.integers(0, NUM_ACTIONS, w.num_envs), expert.act(w))
        obs, _, done, info = w.step(a)
        after = np.where(done[:, None, None, None], info.terminal_observation, obs) if done.any() else obs
        visited, picked, transformed = events_from_observations(prev, after, a)
        np.testing.assert_array_equal(visited, info.visited)
        np.testing.assert_array_equal(picked, info.picked)
        np.testing.assert_array_equal(transformed, info.transformed)
        counts += [(visited >= 0).sum(), (picked >= 0).sum(), (transformed >= 0).sum()]
    assert (counts > 100).all(), counts


def test_subtask_done_is_the_world_s_termination():
    """In single-subtask episodes the world ends an episode with success exactly when the oracle fires."""
    w = BatchedWorld(64, WorldConfig(subtasks="all", object_density=(0.3, 0.6), enemy_appear_prob=0.2,
                                     max_steps=30), seed=4)
    w.reset()
    rng = np.random.default_rng(5)
    expert = ExpertAgent("shortest-path")
    fired = 0
    for _ in range(150):
        verb, obj = w.current_subtask()
        a = np.where(rng.random(w.num_envs) < 0.3, rng.integers(0, NUM_ACTIONS, w.num_envs), expert.act(w))
        _, _, done, info = w.step(a)
        oracle = info.subtask_done(verb, obj)
        np.testing.assert_array_equal(oracle, info.success)
        np.testing.assert_array_equal(oracle, subtask_done(verb, obj, info.visited, info.picked, info.transformed))
        fired += oracle.sum()
    assert fired > 100


def test_subtask_done_on_a_hand_made_map():
    w = make(["@c...", ".....", "....."])
    _, _, _, info = w.step(np.array([A["move_east"]]))
    everything = np.array(ALL_SUBTASKS)
    done = subtask_done(everything[:, 0], everything[:, 1], *(np.repeat(x, len(everything)) for x in
                                                               (info.visited, info.picked, info.transformed)))
    assert [tuple(s) for s in everything[done]] == [(VISIT, COW)]


# ---------------------------------------------------------------- list experts
def test_scripted_subtasks():
    w = make(["@E...", ".....", "....c"], "Visit cow", enemy_lifetime=50)
    kind, obj = w.current_kind_and_object()
    assert scripted_subtasks(w.obs, kind, obj) == (VISIT, COW)
    verb, target = scripted_subtasks(w.obs, kind, obj, enemy_radius=2)
    assert (verb[0], target[0]) == (TRANSFORM, ENEMY)
    verb, target = scripted_subtasks(w.obs, kind, obj, enemy_radius=2, steps_left=np.array([5]), min_steps_left=6)
    assert (verb[0], target[0]) == (VISIT, COW)
    w = make(["@....", ".....", "...Ec"], "Visit cow", enemy_lifetime=50)
    verb, target = scripted_subtasks(w.obs, *w.current_kind_and_object(), enemy_radius=2)
    assert (verb[0], target[0]) == (VISIT, COW)  # too far (cost 4 to its side)


def run_expert(name, layout, steps=30, **kw):
    w = make(layout, "Visit cow", max_steps=100, enemy_lifetime=50)
    agent = ExpertAgent(name, **kw)
    rewards = []
    for _ in range(steps):
        _, reward, done, info = w.step(agent.act(w))
        rewards.append(float(reward[0]))
        if done[0]:
            break
    return rewards


def test_near_optimal_transforms_a_nearby_enemy():
    layout = [".......", ".......", ".......", "@.E....", ".......", ".......", "......c"]
    near = run_expert("near-optimal", layout, enemy_radius=5)
    assert pytest.approx(0.8) in near and near[-1] == pytest.approx(0.9)  # then finishes the list
    shortest = run_expert("shortest-path", layout)
    assert pytest.approx(0.8) not in shortest and shortest[-1] == pytest.approx(0.9)
    assert len(shortest) == 9  # (3, 0) to (6, 6)
    # With the calibrated defaults an enemy right next to the agent is always taken.
    assert run_expert("near-optimal", ["@E.....", ".......", "......c"])[0] == pytest.approx(0.8)


def test_list_experts_work_batched():
    w = BatchedWorld(64, WorldConfig(split="train", enemy_appear_prob=0.3, max_steps=60), seed=8)
    w.reset()
    rng = np.random.default_rng(0)
    for name in ("shortest-path", "near-optimal"):
        agent = ExpertAgent(name)
        for _ in range(15):
            batch = agent.act(w)
            verb, obj = agent.last_subtask
            for i in range(0, w.num_envs, 7):
                single, _ = subtask_expert(w.obs[i:i + 1], verb[i:i + 1], obj[i:i + 1])
                assert single[0] == batch[i]
            w.step(np.where(rng.random(w.num_envs) < 0.2, rng.integers(0, NUM_ACTIONS, w.num_envs), batch))


@pytest.mark.parametrize("name", ["shortest-path", "near-optimal"])
def test_list_experts_succeed(name):
    w = BatchedWorld(200, WorldConfig(split="train"), seed=6, pool_size=200)
    w.reset()
    agent = ExpertAgent(name)
    result = np.full(w.num_envs, -1)
    enemies = 0
    while (result < 0).any():
        _, _, done, info = w.step(agent.act(w))
        enemies += ((info.transformed == ENEMY) & (result < 0)).sum()
        first = done & (result < 0)
        result[first] = info.success[first]
    assert result.mean() >= 0.97
    if name == "near-optimal":
        assert enemies > 10
    else:
        assert enemies == 0


def test_random_agent_and_unknown_name():
    w = BatchedWorld(8, WorldConfig(), seed=0)
    w.reset()
    a = ExpertAgent("random", seed=1).act(w)
    assert a.shape == (8,) and ((a >= 0) & (a < NUM_ACTIONS)).all()
    with pytest.raises(ValueError, match="unknown expert agent 'oracle'"):
        ExpertAgent("oracle")


def test_detour_states_are_where_every_move_closer_to_the_target_is_blocked():
    heart = OBJECT_ID["heart"]

    def detour(layout, verb=VISIT):
        return bool(detour_states(make(layout).obs, np.array([verb]), np.array([heart]))[0])

    assert detour(["@#.h", "....", "...."])             # the one closer move is blocked
    assert not detour(["@..h", "....", "...."])         # the way is free
    assert not detour(["@#..", "...h", "...."])         # south also comes closer, and is free
    assert detour(["@#..", "#..h", "...."])             # both closer moves blocked
    assert not detour(["@h..", "....", "...."], PICK_UP)  # next to its target: nothing to move for
    assert detour(["@#h.", "....", "...."], PICK_UP)     # one cell off its goal, a block in between
    assert not detour(["@#..", "....", "...."])          # no target on the map
    # Two hearts: closer to either counts, so a free way to the nearer one is no detour.
    assert not detour(["h.@#h", ".....", "....."])


def test_blocked_moves_are_blocks_and_the_grid_edge_not_water_or_objects():
    # Agent in the top row (north is off the grid), a block to its west, water south, a cow east.
    world = make(["#@c.", ".~..", "...h"])
    blocked = blocked_moves(world.obs)
    assert blocked.shape == (1, 4)
    assert dict(zip(("north", "south", "west", "east"), blocked[0].tolist())) == {
        "north": True, "south": False, "west": True, "east": False}
    # A 4x4 map: the cells beyond it are blocks, so east of the last column is blocked too.
    world = make(["...@", "....", "....", "h..."])
    assert blocked_moves(world.obs)[0].tolist() == [True, False, False, True]
