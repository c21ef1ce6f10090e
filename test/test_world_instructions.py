"""Instruction semantics on hand-drawn maps: strict order, `all` instructions, cascades, out-of-order
actions, and the forgiving world's regeneration (docs/design.md §3)."""
from __future__ import annotations

import numpy as np
import pytest

from hcrl_ros.world.ansi import parse_layout
from hcrl_ros.world.objects import ACTIONS, OBJECT_ID
from hcrl_ros.world.tasks import KIND_ID, PICK_UP, TRANSFORM, VISIT
from hcrl_ros.world.world import BatchedWorld, WorldConfig

COW, PIG, MILK, HEART, STONE = (OBJECT_ID[n] for n in ("cow", "pig", "milk", "heart", "stone"))


def make(layout, instructions, agent=None, water=(), **cfg):
    cfg.setdefault("enemy_appear_prob", 0.0)
    world = BatchedWorld(1, WorldConfig(**cfg), seed=0)
    world.load_episodes(parse_layout(layout, instructions, agent=agent, water=water))
    return world


def step(world, name):
    obs, reward, done, info = world.step(np.array([ACTIONS.index(name)]))
    return float(reward[0]), bool(done[0]), info


def pointer(world) -> int:
    return int(world.current_instruction[0])


# ---------------------------------------------------------------- order
def test_strict_order_second_instruction_first_does_not_advance():
    w = make(["p@c..", "p....", "....."], "Pick up cow; Pick up pig")
    _, done, _ = step(w, "pick_up_west")        # the second instruction's target first
    assert pointer(w) == 0 and not done
    _, done, _ = step(w, "pick_up_east")
    assert pointer(w) == 1 and not done
    step(w, "move_south")
    reward, done, info = step(w, "pick_up_west")
    assert done and info.success[0] and reward == pytest.approx(0.9)


def test_only_the_current_instruction_counts():
    # Standing on the pig before "Visit cow" is done does not count for the later "Visit pig".
    w = make(["@p.c.", ".....", "....."], "Visit cow; Visit pig")
    step(w, "move_east")
    assert pointer(w) == 0
    step(w, "move_east")
    step(w, "move_east")
    assert pointer(w) == 1
    step(w, "move_west")
    _, done, _ = step(w, "move_west")
    assert done


@pytest.mark.parametrize("instruction,action,advances", [
    ("Pick up cow", "pick_up_east", True),
    ("Pick up cow", "transform_east", False),
    ("Transform cow", "transform_east", True),
    ("Transform cow", "pick_up_east", False),
    ("Visit cow", "pick_up_east", False),
    ("Visit cow", "transform_east", False),
    ("Visit cow", "move_east", True),
    ("Pick up cow", "move_east", False),
])
def test_verbs_are_distinct(instruction, action, advances):
    w = make(["@cc..", ".....", "....."], instruction + "; Visit heart")
    step(w, action)
    assert pointer(w) == int(advances)


def test_pick_up_and_transform_any_instance():
    w = make(["c@c..", ".....", "....."], "Pick up cow; Transform cow; Visit heart")
    step(w, "pick_up_east")
    assert pointer(w) == 1
    step(w, "transform_west")
    assert pointer(w) == 2


# ---------------------------------------------------------------- `all`
def test_all_is_done_when_none_is_left():
    w = make(["c@c..", "..c..", "....."], "Pick up all cow; Visit heart")
    step(w, "pick_up_east")
    assert pointer(w) == 0
    step(w, "pick_up_west")
    assert pointer(w) == 0  # one cow is left
    step(w, "move_south")
    step(w, "pick_up_east")
    assert pointer(w) == 1


def test_transform_all_products_do_not_count():
    w = make(["c@c..", ".....", "....."], "Transform all cow; Pick up all milk")
    step(w, "transform_east")
    step(w, "transform_west")
    assert pointer(w) == 1 and w.counts[0, MILK] == 2
    step(w, "pick_up_east")
    assert pointer(w) == 1
    reward, done, info = step(w, "pick_up_west")
    assert done and info.success[0]


def test_all_counts_removal_by_any_action():
    # "Pick up all X" is done when no X is left, however they went (docs/design.md §3: done by state).
    w = make([".@c..", ".....", "....."], "Pick up all cow; Visit heart")
    step(w, "transform_east")
    assert pointer(w) == 1


def test_all_with_absent_target_is_done_at_once_cascade():
    w = make(["@c...", ".....", "....."], "Pick up cow; Pick up all pig; Transform all heart")
    reward, done, info = step(w, "pick_up_east")
    assert done and info.success[0] and info.instructions_completed[0] == 3
    assert reward == pytest.approx(0.9)


def test_all_whose_target_an_earlier_instruction_removed_cascades():
    w = make(["@c...", ".....", "....."], "Pick up cow; Transform all cow; Visit heart")
    step(w, "pick_up_east")
    assert pointer(w) == 2


def test_first_instruction_all_with_absent_target_is_done_on_the_first_step():
    w = make(["@....", ".....", "....."], "Pick up all pig; Visit heart")
    assert pointer(w) == 0  # completion is checked by steps
    step(w, "no_op")
    assert pointer(w) == 1


def test_cascade_does_not_complete_actions():
    # A following Pick up / Transform never holds by state, even with its target next to the agent.
    w = make(["@cp..", ".....", "....."], "Pick up cow; Pick up pig")
    step(w, "pick_up_east")
    assert pointer(w) == 1


# ---------------------------------------------------------------- visit and its cascade
def test_visit_cascade():
    w = make(["@c...", ".....", "....."], "Visit cow; Visit cow; Pick up all pig; Visit cow; Visit heart")
    step(w, "move_east")
    assert pointer(w) == 4


def test_visit_holds_after_an_action_instruction():
    # The agent stands on a cow while picking up the pig: the following "Visit cow" is done in that step.
    w = make(["..p..", "..c..", "....."], "Pick up pig; Visit cow", agent=(1, 2))
    reward, done, info = step(w, "pick_up_north")
    assert done and info.success[0] and reward == pytest.approx(0.9)


def test_visit_is_done_by_standing_there():
    w = make([".p...", ".....", "....."], "Visit pig; Visit heart", agent=(0, 1))
    step(w, "no_op")
    assert pointer(w) == 1


# ---------------------------------------------------------------- out of order
def test_out_of_order_actions_only_cost_steps_and_can_strand_the_list():
    w = make(["@pc..", ".....", "....."], "Visit cow; Pick up pig", max_steps=8)
    reward, done, _ = step(w, "pick_up_east")  # the only pig, before its turn
    assert reward == pytest.approx(-0.1) and pointer(w) == 0 and not done
    step(w, "move_east")
    step(w, "move_east")
    assert pointer(w) == 1 and w.counts[0, PIG] == 0
    for _ in range(4):
        _, done, _ = step(w, "no_op")
        assert not done
    reward, done, info = step(w, "no_op")
    assert done and info.timeout[0] and not info.success[0] and info.instructions_completed[0] == 1


# ---------------------------------------------------------------- forgiving world
def free_cells(w):
    free = ~w.block[0] & ~w.water[0] & (w.objects[0] < 0)
    free[tuple(w.agent[0])] = False
    return free


def test_forgiving_places_the_current_instructions_missing_target_at_reset():
    w = make(["@....", ".~~..", "....."], "Visit pig; Pick up cow; Transform all heart", forgiving=True)
    assert w.counts[0, PIG] == 1
    assert w.counts[0, COW] == 0    # not yet: only the current instruction's target
    assert w.counts[0, HEART] == 0  # and never for an `all` instruction
    (r, c), = np.argwhere(w.objects[0] == PIG)
    assert not w.water[0, r, c] and not w.block[0, r, c] and (r, c) != tuple(w.agent[0])


def test_forgiving_regenerates_what_an_out_of_order_action_removed_once_it_is_needed():
    w = make(["@ch..", ".....", "....."], "Visit heart; Pick up cow", forgiving=True)
    step(w, "pick_up_east")  # the cow, out of order
    assert w.counts[0, COW] == 0 and w.counts[0, HEART] == 1
    step(w, "move_east")
    step(w, "move_east")     # onto the heart: `Pick up cow` is current, and a cow is placed
    assert pointer(w) == 1 and w.counts[0, COW] == 1


def test_forgiving_regenerates_for_the_next_instruction():
    w = make(["@c...", ".....", "....."], "Pick up cow; Pick up cow; Pick up cow", forgiving=True)
    step(w, "pick_up_east")
    assert pointer(w) == 1 and w.counts[0, COW] == 1


def test_forgiving_does_not_regenerate_all_targets():
    w = make(["@cp..", ".....", "....."], "Visit pig; Transform all cow", forgiving=True)
    step(w, "transform_east")  # the only cow, early
    assert w.counts[0, COW] == 0 and w.counts[0, MILK] == 1
    step(w, "move_east")
    assert w.counts[0, COW] == 0
    reward, done, info = step(w, "move_east")  # onto the pig: the `all` after it is then done at once
    assert done and info.success[0]


def test_forgiving_all_then_visit_same_type():
    # Picking the last milk completes "Pick up all milk"; only then, "Visit milk" being current, is one placed.
    w = make(["@m...", ".....", "....."], "Pick up all milk; Visit milk", forgiving=True)
    step(w, "pick_up_east")
    assert pointer(w) == 1 and w.counts[0, MILK] == 1


def test_forgiving_places_nothing_for_a_later_instruction_after_an_all():
    # "Pick up all stone" done, the stone a later instruction needs comes from transforming the rock: no
    # stone appears in the meantime (it would read as "Pick up all stone" not being done).
    w = make(["@sr..", ".....", "....."], "Pick up all stone; Transform rock; Pick up stone", forgiving=True)
    step(w, "pick_up_east")
    assert pointer(w) == 1 and w.counts[0, STONE] == 0


def test_unforgiving_never_regenerates():
    w = make(["@c...", ".....", "....."], "Visit heart; Pick up cow")
    assert w.counts[0, HEART] == 0
    step(w, "pick_up_east")
    assert w.counts[0].sum() == 0


def test_forgiving_with_no_free_cell_does_not_crash():
    w = make(["@cc", "ccc", "ccc"], "Visit pig", forgiving=True)
    assert w.counts[0, PIG] == 0
    step(w, "no_op")
    assert w.counts[0, PIG] == 0


# ---------------------------------------------------------------- views
def test_current_instruction_and_subtask():
    w = make(["@c...", ".....", "....."], "Visit cow; Pick up all pig; Transform heart")
    kind, obj = w.current_kind_and_object()
    assert (kind[0], obj[0]) == (KIND_ID["visit"], COW)
    step(w, "move_east")
    kind, obj = w.current_kind_and_object()
    verb, obj2 = w.current_subtask()
    assert (kind[0], obj[0]) == (KIND_ID["transform"], HEART) and (verb[0], obj2[0]) == (TRANSFORM, HEART)
    assert [i.text for i in w.instruction_list(0)] == ["Visit cow", "Pick up all pig", "Transform heart"]
    assert (VISIT, PICK_UP) == (0, 1)


def test_current_instruction_once_all_are_done_is_the_last_one():
    w = make(["@c...", ".....", "....."], "Pick up all pig; Transform heart")
    w.current_instruction[0] = 2  # as between the last instruction's completion and the reset inside `step`
    kind, obj = w.current_kind_and_object()
    assert (kind[0], obj[0]) == (KIND_ID["transform"], HEART)
