"""Evaluation: exactly N episodes, the first ones of each row, deterministic per seed; JSON; paper lookups."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hcrl_ros.training import paper_results as paper
from hcrl_ros.training.evaluation import (
    EvalResult, evaluate, make_agent, parse_num_instructions, register_agent,
)
from hcrl_ros.world.experts import ExpertAgent
from hcrl_ros.world.world import BatchedWorld, WorldConfig

ROOT = Path(__file__).resolve().parents[1]
JSON_KEYS = {"agent", "split", "world", "episodes", "seed", "reward", "success", "steps", "instructions_completed",
             "paper"}


def test_counts_exactly_n_episodes_with_uneven_quotas():
    r = evaluate("random", "train", episodes=37, seed=3, max_batch=10)
    assert r.episodes == 37 and r.batch_size == 10
    for a in (r.returns, r.successes, r.episode_steps, r.completed, r.lengths):
        assert len(a) == 37
    assert (r.lengths == 4).all()  # every slot was filled by a finished episode (lengths default to 4)
    assert (r.episode_steps >= 1).all() and (r.episode_steps <= 60).all()


def test_deterministic_for_a_seed_and_different_across_seeds():
    a = evaluate("near-optimal", "train", episodes=40, seed=5, max_batch=16)
    b = evaluate("near-optimal", "train", episodes=40, seed=5, max_batch=16)
    c = evaluate("near-optimal", "train", episodes=40, seed=6, max_batch=16)
    np.testing.assert_array_equal(a.returns, b.returns)
    np.testing.assert_array_equal(a.episode_steps, b.episode_steps)
    assert a.reward == b.reward and a.success == b.success
    assert not np.array_equal(a.returns, c.returns)


def test_counts_the_first_episode_of_each_row_not_the_first_to_finish():
    """With B = N each row contributes its first episode, however long it takes."""
    n = 12
    r = evaluate("random", "train", episodes=n, seed=2, max_batch=n)
    world_seed, agent_seed = (int(s) for s in np.random.SeedSequence(2).generate_state(2))
    world = BatchedWorld(n, WorldConfig(split="train"), seed=world_seed)
    world.reset()
    agent = ExpertAgent("random", seed=agent_seed)
    first = np.full(n, np.nan)
    while np.isnan(first).any():
        _, _, done, info = world.step(agent.act(world))
        new = done & np.isnan(first)
        first[new] = info.episode_return[new]
    np.testing.assert_allclose(r.returns, first)


class RecordingAgent:
    """Near-Optimal, recording the `reset(rows)` calls."""

    def __init__(self, seed=0):
        self.inner = ExpertAgent("near-optimal", seed=seed)
        self.name = "recording"
        self.resets: list[np.ndarray] = []

    def act(self, world):
        return self.inner.act(world)

    def reset(self, rows):
        self.resets.append(np.array(rows))


def test_agent_reset_hook_and_factories():
    agent = RecordingAgent()
    r = evaluate(agent, "train", episodes=20, seed=0, max_batch=8)
    assert r.agent == "recording"
    np.testing.assert_array_equal(agent.resets[0], np.arange(8))
    later = np.concatenate(agent.resets[1:])
    assert len(later) >= 20 and ((later >= 0) & (later < 8)).all()
    # A factory `factory(world, seed) -> agent` works too, and `act`-only agents need no reset.
    r2 = evaluate(lambda world, seed: ExpertAgent("near-optimal", seed=seed), "train", episodes=20, seed=0,
                  max_batch=8, agent_name="near-optimal")
    np.testing.assert_array_equal(r.returns, r2.returns)
    assert r2.paper == paper.table2("near-optimal", "original", "train")


def test_registry_accepts_new_agents():
    register_agent("test-noop", lambda world, seed, checkpoint=None: type(
        "Noop", (), {"act": lambda self, w: np.zeros(w.num_envs, dtype=np.int64)})(), "does nothing")
    r = evaluate("test-noop", "train", episodes=5, seed=0)
    assert r.success == 0.0 and r.steps == 60 and r.paper is None
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("no-such-agent", BatchedWorld(1), 0)


def test_result_json_and_paper_figures():
    r = evaluate("shortest-path", "test3", episodes=10, seed=0, forgiving=True)
    d = r.as_dict()
    assert JSON_KEYS <= set(d)
    json.dumps(d)
    assert d["world"] == "forgiving" and d["paper"]["reward"] == -9.62 and d["paper"]["success_pct"] == 99.1
    # Not the paper's list length: no paper figure; several lengths: a per-length breakdown.
    r = evaluate("shortest-path", "train", episodes=30, seed=0, num_instructions=(1, 2, 3))
    assert r.paper is None
    d = r.as_dict()
    assert set(d["by_num_instructions"]) <= {"1", "2", "3"}
    assert sum(v["episodes"] for v in d["by_num_instructions"].values()) == 30
    assert isinstance(r, EvalResult)


def test_paper_lookup_cells():
    assert paper.table2("near-optimal", "original", "test1") == paper.Cell(-10.30, 99.3)
    assert paper.table2("shortest-path", "original", "test1").reward == -11.94
    assert paper.table2("near-optimal", "forgiving", "train") == paper.Cell(-0.96, 99.6)
    assert paper.table2("shortest-path", "original", "test2") is None  # blank in the paper
    assert paper.table2("near-optimal", "forgiving", "test4") is None
    assert paper.table2("near-optimal", "original", "validation") is None  # no such column
    assert paper.table2("random", "original", "train") is None
    assert paper.table2("flat", "original", "test1") == paper.Cell(-18.83, 0.1)
    # The two Hierarchical-TA-Analogy rows of the Original world: soft first, hard (bold) second.
    assert paper.table2("Hierarchical-TA-Analogy (soft)", "original", "train") == paper.Cell(-1.38, 92.6)
    hard = paper.table2("hierarchical", "original", "test2")
    assert (hard.reward, hard.success_pct, hard.bold) == (-14.75, 40.3, True)
    assert paper.table2("hierarchical", "forgiving", "test1").reward == -11.06
    assert paper.table2("Hierarchical-Analogy", "original", "test4") == paper.Cell(-10.66, 57.7)
    assert paper.table5("soft", "test2") == paper.Cell(-16.24, 22.0)
    assert paper.table5("hard", "test1") == paper.table2("hierarchical", "original", "test1")
    assert paper.TABLE1["w/o Analogy"]["unseen"].reward == -1.88
    assert paper.TABLE1["w/ Analogy"]["unseen"].accuracy_pct == 99.6
    assert paper.TABLE4["w/o Analogy"]["unseen"].success_pct == 42.1
    with pytest.raises(ValueError):
        paper.table2("near-optimal", "nowhere", "train")


def test_parse_num_instructions():
    assert parse_num_instructions(None) is None
    assert parse_num_instructions("20") == (20,)
    assert parse_num_instructions("1-4") == (1, 2, 3, 4)
    assert parse_num_instructions("5,1-2") == (1, 2, 5)
    with pytest.raises(ValueError):
        parse_num_instructions("x")


def _hcrl(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "hcrl_ros.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=120)


def test_cli_eval_json_subprocess():
    p = _hcrl("eval", "--agent", "shortest-path", "--split", "train", "--episodes", "20", "--seed", "1", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert JSON_KEYS <= set(d)
    assert d["episodes"] == 20 and d["agent"] == "shortest-path" and d["split"] == "train"
    assert d["paper"] == paper.table2("shortest-path", "original", "train").as_dict()
    # Several cells: one object with a list; the table form prints the paper's figure.
    p = _hcrl("eval", "--agent", "random,near-optimal", "--split", "train,validation", "--episodes", "4", "--json",
              "--no-progress")
    assert p.returncode == 0, p.stderr
    assert len(json.loads(p.stdout)["results"]) == 4
    p = _hcrl("eval", "--agent", "near-optimal", "--split", "train", "--episodes", "4", "--world", "forgiving")
    assert p.returncode == 0 and "-0.96" in p.stdout and "99.6%" in p.stdout
    p = _hcrl("eval", "--agent", "nobody", "--episodes", "4")
    assert p.returncode == 2 and "unknown agent" in p.stderr


def test_diagnose_meta_counts_each_episode_once_and_tells_a_trained_meta_controller_from_a_fresh_one():
    import torch
    from hcrl_ros.agents.meta_controller import MetaController
    from hcrl_ros.agents.subtask_controller import SubtaskController
    from hcrl_ros.training.meta_diagnosis import first_errors, format_counts
    subtask = SubtaskController.load("models/subtask_controller.pt")
    torch.manual_seed(0)
    trained = first_errors(MetaController.load("models/meta_controller.pt"), subtask, "train", 30, batch=30)
    fresh = first_errors(MetaController(), subtask, "train", 30, batch=30)
    for counts in (trained, fresh):
        assert sum(counts.values()) == 30
        assert all(why.split(":")[0].split(" (")[0] in ("ahead", "behind", "enemy", "arguments", "none")
                   for _, why in counts), counts
        assert "(30)" in format_counts(counts)
    assert sum(n for (ok, _), n in trained.items() if ok) >= 20          # seen here: 60 of 60 (of 60 episodes)
    assert sum(n for (ok, why), n in fresh.items() if why == "none") <= 3  # an untrained one errs at once
    p = _hcrl("diagnose-meta", "--checkpoint", "models/meta_controller.pt", "--split", "train", "--episodes", "6",
              "--world", "forgiving")
    assert p.returncode == 0 and "forgiving world, 6 episodes" in p.stdout and "(6)" in p.stdout, p.stdout + p.stderr


def test_near_optimal_meta_runs_a_learned_subtask_controller_on_the_true_pointer():
    """The ceiling agent: the scripted subtask choice over the shipped subtask controller completes short
    lists; without a subtask controller checkpoint it is a clear error."""
    with pytest.raises(ValueError, match="needs --checkpoint"):
        evaluate("near-optimal-meta", split="train", episodes=4)
    res = evaluate("near-optimal-meta", split="train", episodes=60, seed=1, num_instructions=1,
                   checkpoint="models/subtask_controller.pt")
    assert res.episodes == 60 and res.success > 0.85, res.success   # seen here: 1.0


def test_hierarchical_eval_over_another_subtask_controller(tmp_path):
    """`hcrl eval --agent hierarchical --subtask-checkpoint S`: the meta controller runs over S (an untrained
    subtask controller fails where the shipped one succeeds); other agents refuse the option."""
    import torch
    from hcrl_ros.agents.checkpoint import save_checkpoint
    from hcrl_ros.agents.subtask_controller import SubtaskController
    torch.manual_seed(0)
    fresh = SubtaskController.load("models/subtask_controller.pt")
    fresh = SubtaskController(fresh.config)
    save_checkpoint(tmp_path / "fresh.pt", fresh)
    run = lambda **kw: evaluate("hierarchical", "train", 40, seed=1, checkpoint="models/meta_controller.pt", **kw)  # noqa: E731
    assert run().success > 0.7
    assert run(agent_options={"subtask_checkpoint": str(tmp_path / "fresh.pt")}).success < 0.2
    p = _hcrl("eval", "--agent", "near-optimal", "--episodes", "4", "--subtask-checkpoint", str(tmp_path / "fresh.pt"))
    assert p.returncode == 2 and "applies to the hierarchical agent" in p.stderr


@pytest.mark.parametrize("agent", ["random", "near-optimal"])
def test_reward_parts_add_up_to_each_episodes_return(agent):
    """`hcrl eval --reward-parts`: steps, water, enemies and the list's reward, counted per episode from the
    world's rules, add up to the mean reward; the random agent walks into water and blocks, the expert transforms
    enemies and never moves into a block."""
    r = evaluate(agent, "test1", 60, seed=5)
    parts = r.reward_parts()
    assert parts["steps"] + parts["water"] + parts["enemies"] + parts["lists_done"] == pytest.approx(r.reward, abs=1e-4)
    assert r.as_dict()["reward_parts"] == parts
    busy = parts["water_steps"] if agent == "random" else parts["enemies_transformed"]
    assert busy > 0.5, parts
    # moves into a block or off the grid: the random agent's are wasted steps, the expert makes none
    assert (parts["blocked_steps"] > 1.0) if agent == "random" else (parts["blocked_steps"] == 0.0), parts
