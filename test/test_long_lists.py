"""Lists longer than any split's (up to MAX_LIST_LENGTH = 50): the step limit rule, generation, the batched
world with an expert and the learned agent, the meta controller's memory and baseline; Figure 4's bands,
Figure 7's value maps and Table 2's gap column."""
from __future__ import annotations

import json
import math
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
import torch

from hcrl_ros.agents.meta_controller import MetaController, baseline_slots
from hcrl_ros.training import paper_results as paper
from hcrl_ros.training.evaluation import evaluate, format_table
from hcrl_ros.commands.meta_commands import mean_band, near_optimal_gaps, wilson_interval
from hcrl_ros.world.objects import AGENT_CHANNEL, BLOCK_CHANNEL, FIRST_OBJECT_CHANNEL, OBJECT_ID
from hcrl_ros.world.tasks import MAX_LIST_LENGTH, get_split, parse_instruction_list
from hcrl_ros.world.world import BatchedWorld, WorldConfig

ROOT = Path(__file__).resolve().parents[1]
META = ROOT / "models" / "meta_controller.pt"
SUBTASK = ROOT / "models" / "subtask_controller.pt"


def test_step_limit_is_table_8s_up_to_the_splits_length_then_its_budget_per_instruction():
    assert MAX_LIST_LENGTH == 50
    assert [get_split("test1").step_limit(k) for k in (1, 20, 21, 50)] == [250, 250, 263, 625]
    assert [get_split("train").step_limit(k) for k in (4, 5, 50)] == [60, 75, 750]
    assert get_split("test3").step_limit(50) == 500
    config = WorldConfig(split="test1", num_instructions=(5, 50))
    assert (config.step_limit, config.list_slots) == (625, 50)
    assert (WorldConfig(split="test1").step_limit, WorldConfig(split="test1").list_slots) == (250, 20)
    fixed = WorldConfig(split="test1", instructions=tuple(parse_instruction_list("; ".join(["Visit cow"] * 30))))
    assert (fixed.step_limit, fixed.list_slots) == (375, 30)
    assert WorldConfig(split="test1", num_instructions=(50,), max_steps=100).step_limit == 100


@pytest.mark.parametrize("split", ["test1", "test4"])
def test_fifty_instruction_lists_through_the_batched_world_and_the_near_optimal_expert(split):
    world = BatchedWorld(4, WorldConfig(split=split, num_instructions=(50,)), seed=1)
    world.reset()
    assert world.instructions.shape == (4, 50, 2) and (world.num_instructions == 50).all()
    assert world.max_steps == get_split(split).step_limit(50)
    res = evaluate("near-optimal", split, episodes=12, seed=2, num_instructions=50)
    assert res.success == 1.0 and (res.completed == 50).all() and res.max_steps == world.max_steps
    assert (res.episode_steps > get_split(split).max_steps * 0.9).any()  # they need the longer limit


def test_generation_redraws_lists_whose_objects_do_not_fit_and_refuses_a_fixed_one_that_cannot():
    world = BatchedWorld(64, WorldConfig(split="test4", num_instructions=(50,), map_sizes=(7,),
                                         block_density=(0.1, 0.1)), seed=0)
    world.reset()  # Test #4's lists of 50 need up to ~48 objects: a 7 x 7 map often lacks the room
    free = (world.block == 0).reshape(64, -1).sum(1) - 1
    assert ((world.objects >= 0).reshape(64, -1).sum(1) <= free).all()
    pick_ups = "; ".join(f"Pick up {o}" for o in ("cow", "pig", "rock", "tree", "candy", "diamond", "milk")
                         for _ in range(9))
    too_many = tuple(parse_instruction_list(pick_ups))[:50]
    with pytest.raises(ValueError, match="needs 50 objects but a map of 7 x 7 has only 48 cells"):
        BatchedWorld(1, WorldConfig(instructions=too_many, map_sizes=(7,))).reset()


def test_learned_agent_reads_past_the_twentieth_slot_of_its_memory():
    res = evaluate("hierarchical", "test3", episodes=1, seed=0, num_instructions=24, checkpoint=str(META))
    assert res.completed.max() > 20, res.completed


def test_baseline_slots_pad_a_short_memory_and_merge_the_tail_of_a_long_one():
    pointer = torch.tensor([[0.0, 0.25, 0.25, 0.5]])
    mask = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    assert baseline_slots(pointer, mask, 6).tolist() == [[0, 0.25, 0.25, 0.5, 0, 0, 1, 1, 1, 0, 0, 0]]
    assert baseline_slots(pointer, mask, 2).tolist() == [[0, 1.0, 1, 1]]
    model = MetaController()
    state = model.initial_state(3, 50)
    assert state.pointer.shape == (3, 50) and model.reset_rows(state, torch.tensor([1])).pointer.shape == (3, 50)


def test_wilson_interval_and_mean_band():
    low, high = wilson_interval(8, 10)
    assert (round(low, 3), round(high, 3)) == (0.490, 0.943)   # the textbook values
    assert wilson_interval(0, 20)[0] == 0.0 and 0.1 < wilson_interval(0, 20)[1] < 0.2
    assert wilson_interval(20, 20)[1] == 1.0 and wilson_interval(20, 20)[0] > 0.8
    m, lo, hi = mean_band([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5 and math.isclose(hi - m, 1.96 * np.std([1, 2, 3, 4], ddof=1) / 2) and math.isclose(m - lo, hi - m)
    assert mean_band([5.0]) == (5.0, 5.0, 5.0)
    with pytest.raises(ValueError):
        wilson_interval(0, 0)


def test_figure7_value_maps_of_the_shipped_subtask_controller(tmp_path):
    from hcrl_ros.commands.figure7 import main, map_without_enemy

    out = tmp_path / "f7.png"
    assert main(Namespace(checkpoint=str(SUBTASK), subtasks="Visit cow; Pick up cow", seed=0, out=str(out))) == 0
    assert out.stat().st_size > 10_000
    data = json.loads(out.with_suffix(".json").read_text())
    assert [(s["subtask"], s["seen"]) for s in data["subtasks"]] == [("[visit, cow]", True), ("[pick_up, cow]", False)]
    obs = map_without_enemy(0)
    assert not obs[AGENT_CHANNEL].any() or obs[AGENT_CHANNEL].sum() == 1
    cows = np.argwhere(obs[FIRST_OBJECT_CHANNEL + OBJECT_ID["cow"]])
    for s in data["subtasks"]:
        values = np.array([[np.nan if v is None else v for v in row] for row in s["values"]])
        assert np.isnan(values[obs[BLOCK_CHANNEL] == 1]).all() and np.isfinite(values[obs[BLOCK_CHANNEL] == 0]).all()
        best = np.unravel_index(np.nanargmax(values), values.shape)
        # the critic values most a cell at or next to a cow (the paper: high values around the target)
        assert np.abs(cows - np.array(best)).sum(1).min() <= 1, (s["subtask"], best, cows)
    assert main(Namespace(checkpoint=str(SUBTASK), subtasks="Pick up all cow", seed=0, out=str(out))) == 2


def test_table2_gap_is_the_agent_minus_the_near_optimal_expert_beside_the_papers():
    assert [paper.table2_gap("Hierarchical-TA-Analogy (hard)", "original", s) for s in
            ("train", "test1", "test2", "test3", "test4")] == [0.08, -1.0, None, -0.62, None]
    expert = evaluate("near-optimal", "train", episodes=20, seed=3)
    agent = evaluate("shortest-path", "train", episodes=20, seed=3, agent_name="Hierarchical-TA-Analogy (hard)")
    agent.paper_row = "Hierarchical-TA-Analogy (hard)"
    gaps = near_optimal_gaps([expert, agent])
    assert gaps[0] is None and gaps[1] == (agent.reward - expert.reward, 0.08)
    table = format_table([expert, agent], gaps)
    assert table.splitlines()[3].endswith(f"{agent.reward - expert.reward:>+6.2f} {'+0.08':>6}")


def test_gym_env_and_picture_of_a_fifty_instruction_list():
    from hcrl_ros.world.gym_env import InstructionGridEnv
    from hcrl_ros.world.render import render_rgb

    env = InstructionGridEnv(split="test3", num_instructions=(50,))
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and obs["num_instructions"] == 50 and len(info["instructions"]) == 50
    short = BatchedWorld(1, WorldConfig(split="test3"), seed=0)
    short.reset()
    env.world.current_instruction[0] = 40  # the panel shows a window around the current instruction
    assert render_rgb(env.world).shape == render_rgb(short).shape


def test_learned_meta_node_policy_takes_a_fifty_instruction_list():
    from hcrl_ros.protocol import InstructionList, ObservationInfo, TerminationInfo
    from hcrl_ros.rounds.policies import LearnedMeta

    world = BatchedWorld(1, WorldConfig(split="test3", num_instructions=(50,)), seed=0)
    world.reset()
    ins = world.instruction_list(0)
    listing = InstructionList(0, "test3", np.array([i.kind for i in ins]), np.array([i.obj for i in ins]),
                              tuple(i.text for i in ins), world.max_steps)
    policy = LearnedMeta(MetaController.load(META))
    info = ObservationInfo(0, 0, 10, int(world.agent[0, 0]), int(world.agent[0, 1]), 0.0, 0.0, False, False, 0, 50,
                           0, ins[0].text)
    decision, = policy.decide([0], [world.obs[0]], [info], [listing], [TerminationInfo(0, 0, None, None, 0.0, False)],
                              np.array([True]))
    assert len(decision.pointer_distribution) == 50 and decision.pointer == 0
    assert (decision.verb, decision.target) == (ins[0].kind, ins[0].obj)  # kinds 0..2 are verbs; test3 has no `all`
