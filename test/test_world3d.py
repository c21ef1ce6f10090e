"""The 3D block world (docs/design.md §8): splits, instruction parsing, generation's guarantees, every rule
on hand-made maps, invariants and reward bookkeeping over random steps, bad poses, and the fast renderer
against the reference ray caster on every pose."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hcrl_ros.world3d import generation
from hcrl_ros.world3d.blocks import (
    BLACK, COLOUR_ID, EMPTY, FIRST_BLOCK, GREEN, GRID_SIZE as G, LOOK_DOWN, LOOK_LEFT, LOOK_RIGHT, LOOK_UP,
    MOVE_BACKWARD, MOVE_FORWARD, NO_OP, NUM_ACTIONS, PICK_UP_ACTION, PITCHES, TRANSFORM_ACTION, WALL,
)
from hcrl_ros.world3d.render import BatchRenderer, check_poses, reference_render
from hcrl_ros.world3d.tasks import (
    ALL_INSTRUCTIONS, SEEN_INSTRUCTIONS, SPLITS, UNSEEN_INSTRUCTIONS, get_split, parse_instruction,
    parse_instruction_list,
)
from hcrl_ros.world3d.world import BatchedWorld3D, World3DConfig

_LETTERS = {"r": "red", "b": "blue", "g": "green", "y": "yellow", "n": "brown", "p": "purple", "k": "black"}
_CODE = {"#": WALL, ".": EMPTY, "A": EMPTY, **{ch: FIRST_BLOCK + COLOUR_ID[name] for ch, name in _LETTERS.items()}}


def episode(layout: str, yaw: int, instructions: str) -> generation.Episodes3D:
    """One episode from a map drawn inside the outer ring: '#' wall, '.' floor, 'A' the agent, r b g y n(brown)
    p k(black) blocks."""
    rows = [r.strip() for r in layout.strip().splitlines()]
    cells = np.full((G, G), WALL, dtype=np.int8)
    agent = None
    for i, row in enumerate(rows):
        for j, ch in enumerate(row):
            cells[1 + i, 1 + j] = _CODE[ch]
            if ch == "A":
                agent = (1 + i, 1 + j)
    table = np.zeros((1, 20, 2), dtype=np.int64)
    parsed = parse_instruction_list(instructions)
    table[0, : len(parsed)] = [(p.verb, p.colour) for p in parsed]
    return generation.Episodes3D(cells[None], np.array([agent]), np.array([yaw]), table, np.array([len(parsed)]))


def world_with(layout, yaw, instructions, **config) -> BatchedWorld3D:
    w = BatchedWorld3D(1, World3DConfig(green_appear_prob=0.0, **config), seed=0)
    w.reset()
    w.load_episodes(episode(layout, yaw, instructions))
    return w


ROOM = """
..........
..........
....r.....
..........
....A.....
..........
..........
..........
..........
..........
"""


# ------------------------------------------------------------------ splits and instructions
def test_splits_follow_table3_and_every_unseen_pair_is_seen_in_parts():
    assert len(ALL_INSTRUCTIONS) == 18 and len(SEEN_INSTRUCTIONS) == 12 and len(UNSEEN_INSTRUCTIONS) == 6
    assert set(SEEN_INSTRUCTIONS).isdisjoint(UNSEEN_INSTRUCTIONS)
    assert GREEN not in {i.colour for i in ALL_INSTRUCTIONS}
    for u in UNSEEN_INSTRUCTIONS:
        assert any(s.verb == u.verb for s in SEEN_INSTRUCTIONS) and any(s.colour == u.colour for s in SEEN_INSTRUCTIONS)
    assert [(s.name, s.max_instructions, set(s.instructions) == set(SEEN_INSTRUCTIONS)) for s in SPLITS.values()] == [
        ("train", 4, True), ("test1", 20, True), ("test2", 20, False)]
    assert set(get_split("test2").instructions) == set(UNSEEN_INSTRUCTIONS)


@pytest.mark.parametrize("text, message", [
    ("Visit orange", "unknown colour 'orange'"), ("Visit green", "unknown colour 'green'"),
    ("Pick up all red", "expected one colour after 'Pick up'"), ("Jump red", "unknown verb 'jump'"), ("", "empty"),
])
def test_bad_instructions_are_named(text, message):
    with pytest.raises(ValueError, match=message):
        parse_instruction_list(text) if text else parse_instruction(text)
    assert str(parse_instruction("  transform   BLACK ")) == "Transform black"


# ------------------------------------------------------------------ generation
@pytest.mark.parametrize("split", ["train", "test1", "test2"])
def test_generated_episodes_are_solvable(split):
    s = get_split(split)
    ep = generation.generate(np.random.default_rng(5), 400, split=s, lengths=(s.max_instructions,), fixed_list=None,
                             wall_density=(0.0, 0.2), block_density=(0.0, 0.1), max_blocks_per_colour=2)
    n = len(ep)
    check_poses(ep.cells, ep.agent, ep.yaw, np.zeros(n, dtype=np.int64))
    floor = ep.cells == EMPTY
    reach = generation.reachable(floor, ep.agent)
    np.testing.assert_array_equal(reach, floor)  # every floor cell is reachable
    blocks = ep.cells >= FIRST_BLOCK
    assert not (blocks & ~generation.neighbour_of(reach)).any()  # every block can be faced
    have = np.stack([(ep.cells == FIRST_BLOCK + c).sum((1, 2)) for c in range(7)], 1)
    assert (have >= generation.required_colours(ep.instructions, ep.num_instructions)).all()
    assert not (ep.cells == FIRST_BLOCK + GREEN).any()
    allowed = {(i.verb, i.colour) for i in s.instructions}
    assert {tuple(x) for x in ep.instructions[:, : s.max_instructions].reshape(-1, 2).tolist()} <= allowed


def test_required_colours_follow_the_list():
    ins = np.zeros((1, 20, 2), dtype=np.int64)
    parsed = parse_instruction_list("Transform red; Visit black; Pick up black; Pick up black; Visit red")
    ins[0, :5] = [(p.verb, p.colour) for p in parsed]
    req = generation.required_colours(ins, np.array([5]))[0]
    assert req[COLOUR_ID["red"]] == 2 and req[BLACK] == 1 and req.sum() == 3  # the transform makes one black


# ------------------------------------------------------------------ rules
def test_looking_turns_and_pitches_within_limits():
    w = world_with(ROOM, 0, "Visit blue")
    for action, yaw, pitch in [(LOOK_RIGHT, 1, 0), (LOOK_RIGHT, 2, 0), (LOOK_LEFT, 1, 0), (LOOK_LEFT, 0, 0),
                               (LOOK_LEFT, 3, 0), (LOOK_UP, 3, 1), (LOOK_UP, 3, 1), (LOOK_DOWN, 3, 0),
                               (LOOK_DOWN, 3, -1), (LOOK_DOWN, 3, -1), (NO_OP, 3, -1)]:
        _, reward, done, _ = w.step([action])
        assert (w.yaw[0], w.pitch[0]) == (yaw, pitch) and reward[0] == pytest.approx(-0.1) and not done[0]


def test_moves_follow_the_yaw_and_stop_at_walls_and_blocks():
    w = world_with(ROOM, 0, "Visit blue")  # agent at (5, 5) facing north; red at (3, 5)
    w.step([MOVE_FORWARD])
    assert tuple(w.agent[0]) == (4, 5)
    w.step([MOVE_FORWARD])
    assert tuple(w.agent[0]) == (4, 5)  # the red block stops it
    w.step([MOVE_BACKWARD])
    assert tuple(w.agent[0]) == (5, 5)
    w.step([LOOK_RIGHT])
    for _ in range(6):
        w.step([MOVE_FORWARD])
    assert tuple(w.agent[0]) == (5, 10)  # the outer wall stops it
    w.step([LOOK_UP])
    w.step([MOVE_BACKWARD])
    assert tuple(w.agent[0]) == (5, 9)  # pitch does not change the direction of a move


def test_visit_is_facing_pick_up_removes_transform_blackens_and_the_list_ends_with_plus_one():
    w = world_with(ROOM, 0, "Visit red; Transform red; Visit black; Pick up black")
    w.step([MOVE_FORWARD])  # now facing red
    assert w.current_instruction[0] == 1 and w.facing_colour()[0] == COLOUR_ID["red"]
    _, reward, _, info = w.step([TRANSFORM_ACTION])
    assert w.cells[0, 3, 5] == FIRST_BLOCK + BLACK and info.transformed[0] == COLOUR_ID["red"]
    assert w.current_instruction[0] == 3  # 'Visit black' held at once: cascaded
    assert reward[0] == pytest.approx(-0.1)
    _, reward, done, info = w.step([PICK_UP_ACTION])
    assert info.success[0] and done[0] and info.picked[0] == BLACK and reward[0] == pytest.approx(0.9)
    assert info.episode_return[0] == pytest.approx(3 * -0.1 + 1.0)
    assert info.terminal_observation is not None


def test_walls_cannot_be_picked_up_and_out_of_order_actions_do_not_advance():
    w = world_with(ROOM, 2, "Pick up red")
    for _ in range(5):
        w.step([MOVE_FORWARD])
    assert tuple(w.agent[0]) == (10, 5)
    _, _, _, info = w.step([PICK_UP_ACTION])
    assert w.cells[0, 11, 5] == WALL and info.picked[0] == -1
    w2 = world_with(ROOM.replace("....A.....", "....Ab....", 1), 1, "Pick up red")
    _, _, _, info = w2.step([PICK_UP_ACTION])  # picks the blue block: no progress
    assert info.picked[0] == COLOUR_ID["blue"] and w2.current_instruction[0] == 0 and w2.cells[0, 5, 6] == EMPTY


def test_transforming_the_green_block_gives_0_9_and_it_vanishes_after_its_lifetime():
    w = world_with(ROOM.replace("....A.....", "....Ag....", 1), 1, "Visit red", green_lifetime=3)
    _, reward, _, info = w.step([TRANSFORM_ACTION])
    assert reward[0] == pytest.approx(0.8) and info.transformed[0] == GREEN and w.green_age[0] == -1
    w = world_with(ROOM.replace("....A.....", "....Ag....", 1), 0, "Visit red", green_lifetime=3)
    for _ in range(2):
        w.step([NO_OP])
    assert w.cells[0, 5, 6] == FIRST_BLOCK + GREEN
    w.step([NO_OP])
    assert w.cells[0, 5, 6] == EMPTY and w.green_age[0] == -1


def test_timeout_ends_the_episode():
    w = world_with(ROOM, 0, "Visit blue", max_steps=3)
    for i in range(3):
        _, _, done, info = w.step([NO_OP])
    assert done[0] and info.timeout[0] and not info.success[0] and info.steps[0] == 3
    assert w.steps[0] == 0  # reset


def test_invariants_and_rewards_over_random_steps():
    w = BatchedWorld3D(64, World3DConfig(split="train", green_appear_prob=0.3, max_steps=40), seed=3)
    w.reset()
    rng = np.random.default_rng(2)
    totals = np.zeros(64)
    for _ in range(200):
        a = rng.integers(0, NUM_ACTIONS, 64)
        _, reward, done, info = w.step(a)
        expected = -0.1 + 0.9 * (info.transformed == GREEN) + 1.0 * info.success
        np.testing.assert_allclose(reward, expected, rtol=1e-6)
        totals += reward
        np.testing.assert_allclose(info.episode_return[done], totals[done], rtol=1e-5)
        totals[done] = 0
        check_poses(w.cells, w.agent, w.yaw, w.pitch)
        greens = (w.cells == FIRST_BLOCK + GREEN).sum((1, 2))
        assert (greens <= 1).all()
        np.testing.assert_array_equal(greens == 1, w.green_age >= 0)
    np.testing.assert_array_equal(w.obs, BatchRenderer().render(w.cells, w.agent, w.yaw, w.pitch))


def test_bad_actions_and_poses_are_refused_by_name():
    w = world_with(ROOM, 0, "Visit red")
    with pytest.raises(ValueError, match="action 9 .* out of range 0..8"):
        w.step([9])
    with pytest.raises(ValueError, match="shape"):
        w.step([0, 0])
    ep = episode(ROOM, 0, "Visit red")
    for field, value, message in [("agent", [[0, 3]], "outside the map's inside"), ("agent", [[3, 5]], "non-empty"),
                                  ("yaw", [4], "yaw 4 outside 0..3")]:
        bad = generation.Episodes3D(**{**vars(ep), field: np.array(value)})
        with pytest.raises(ValueError, match=message):
            w.load_episodes(bad)
    with pytest.raises(ValueError, match="pitch 2 outside -1..1"):
        check_poses(ep.cells, ep.agent, ep.yaw, np.array([2]))
    with pytest.raises(ValueError, match="unknown 3D split"):
        World3DConfig(split="validation")


# ------------------------------------------------------------------ rendering
def test_fast_renderer_equals_the_reference_on_every_pose():
    rng = np.random.default_rng(11)
    ep = generation.generate(rng, 36, split=get_split("test1"), lengths=(20,), fixed_list=None,
                             wall_density=(0.0, 0.3), block_density=(0.0, 0.1), max_blocks_per_colour=2)
    # Every pose three times, on different maps; a green block in some.
    yaw = np.repeat(np.arange(4), 9)
    pitch = np.tile(np.repeat(np.array(PITCHES), 3), 4)
    cells = ep.cells.copy()
    free = cells == EMPTY
    free[np.arange(36), ep.agent[:, 0], ep.agent[:, 1]] = False
    green = generation.pick_cells(rng, free)[::2]
    cells[np.arange(0, 36, 2), green[:, 0], green[:, 1]] = FIRST_BLOCK + GREEN
    fast = BatchRenderer().render(cells, ep.agent, yaw, pitch)
    ref = reference_render(cells, ep.agent, yaw, pitch)
    assert fast.shape == (36, 3, 64, 64) and fast.dtype == np.uint8
    for i in range(36):
        differ = (fast[i] != ref[i]).any(0).sum()
        assert not differ, f"pose yaw {yaw[i]} pitch {pitch[i]}: {differ} pixels differ"
    # Not blank: most images show several colours (one facing a wall or block close up shows only that).
    assert sum(np.unique(f.reshape(3, -1), axis=1).shape[1] >= 4 for f in fast) >= 20


def test_a_block_in_front_fills_the_image_and_walls_occlude():
    w = world_with(ROOM, 0, "Visit blue")
    w.step([MOVE_FORWARD])
    image = w.obs[0].reshape(3, -1)
    assert np.unique(image, axis=1).shape[1] == 1  # only the red block's face
    assert (image[0] > 150).all() and (image[2] < 80).all()
    hidden = world_with("""
..........
..........
....r.....
....#.....
....A.....
..........
..........
..........
..........
..........
""", 0, "Visit blue")
    red = (hidden.obs[0, 0] > 150) & (hidden.obs[0, 1] < 80) & (hidden.obs[0, 2] < 80)
    assert not red.any()  # the wall hides the red block


def test_bench_world_3d_reports_frames_beside_the_reference_and_the_2d_world():
    import argparse

    from hcrl_ros.bench import bench_world
    result = bench_world(argparse.Namespace(world="3d", batch_sizes="8", splits="train", seconds=0.01, json=True))
    (row,) = result["results"]
    assert result["world"] == "3d" and row["batch"] == 8
    assert row["frames_per_s"] > 0 and row["reference_frames_per_s"] > 0 and row["world2d_steps_per_s"] > 0
    assert row["speedup_vs_reference"] == pytest.approx(row["frames_per_s"] / row["reference_frames_per_s"])


# ------------------------------------------------------------------ experts
def test_experts_solve_the_train_split_and_near_optimal_takes_the_green_block():
    from hcrl_ros.world3d.experts import evaluate
    results = {agent: evaluate(agent, "train", 40, seed=1, batch=40) for agent in ("shortest_path", "near_optimal")}
    assert all(r["success"] == 1.0 and r["episodes"] == 40 for r in results.values()), results
    # The green block's +0.9 shows: Near-Optimal earns more than Shortest-Path.
    assert results["near_optimal"]["reward"] > results["shortest_path"]["reward"]


def test_hcrl_table3_prints_the_experts_beside_the_paper(capsys):
    from hcrl_ros.cli import main
    assert main(["table3", "--episodes", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)["table3"]
    assert out["paper"]["Ours"]["seen_20"]["reward"] == -15.60
    assert set(out["ours"]) == {"Shortest-Path", "Near-Optimal"}
    assert out["ours"]["Shortest-Path"]["unseen_20"]["split"] == "test2"
    cells = [cell for row in out["ours"].values() for cell in row.values()]
    assert len(cells) == 6 and all(cell["success"] == 1.0 and cell["episodes"] == 2 for cell in cells)
    assert main(["table3", "--episodes", "0"]) == 2


def test_hcrl_eval_world_3d_runs_its_experts_and_names_what_it_lacks(capsys):
    from hcrl_ros.cli import main
    assert main(["eval", "--world", "3d", "--agent", "shortest-path", "--split", "train", "--episodes", "3",
                 "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert (result["agent"], result["split"], result["episodes"], result["success"]) == ("shortest_path", "train", 3, 1.0)
    assert main(["eval", "--world", "3d", "--split", "test3"]) == 2
    assert "unknown 3D split 'test3'" in capsys.readouterr().err
    assert main(["eval", "--world", "3d", "--agent", "hierarchical"]) == 2
    assert "unknown 3D agent 'hierarchical'" in capsys.readouterr().err


def test_hcrl_render_world_3d_writes_a_gif_of_an_expert(tmp_path, capsys):
    from PIL import Image

    from hcrl_ros.cli import main
    out = tmp_path / "e.gif"
    assert main(["render", "--world", "3d", "--split", "train", "--max-steps", "5", "--out", str(out)]) == 0
    with Image.open(out) as gif:
        assert gif.n_frames == 6 and gif.size == (620, 230)
    assert main(["render", "--world", "3d", "--agent", "flat", "--out", str(out)]) == 2
    assert "unknown agent 'flat'" in capsys.readouterr().err
