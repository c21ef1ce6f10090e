"""Faithful transport: episodes run through the nodes (`hcrl run --json --trajectory`) are exactly the
episodes of the same seed and policies run in-process on BatchedWorld(1) by the world's own ExpertAgent:
the same action sequences, per-step rewards, returns, step counts and outcomes.

Every action the env node applied reached it over ROS from the subtask controller, which computed it from
the observation and the meta controller's subtask it received over ROS; the env node logs what it applied
(its `trajectory_log` parameter, read back by `hcrl run --trajectory`), so nothing depends on a third
subscriber keeping up.
"""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from hcrl_ros.ros.bench_nodes import reference_episodes


@pytest.mark.parametrize("split,seed,extra,enemy_aware", [
    ("train", 2, [], True),                          # Near-Optimal: transforms enemies, crosses water
    ("validation", 3, ["--shortest-path"], False),   # Shortest-Path, 7-instruction lists
])
def test_nodes_reproduce_the_in_process_episodes(process, tmp_path, split, seed, extra, enemy_aware):
    episodes = 3
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--episodes", str(episodes), "--split", split,
                   "--seed", str(seed), "--json", "--trajectory", "--namespace", f"/hcrl_faithful_{split}",
                   "--log-dir", str(tmp_path / "logs"), *extra], name=f"hcrl-run-{split}")
    assert run.wait(120) == 0, run.output()
    result = json.loads(next(line for line in run.output().splitlines() if line.startswith("{")))
    got = result["episodes"]
    expected = reference_episodes(episodes, split=split, seed=seed, enemy_aware=enemy_aware)
    assert len(got) == episodes and not any(e["aborted"] for e in got)
    for e, ref in zip(got, expected):
        assert e["actions"] == ref["actions"], f"episode {e['episode']}: actions differ"
        assert np.array_equal(np.float32(e["rewards"]), np.float32(ref["rewards"])), f"episode {e['episode']}"
        assert e["steps"] == ref["steps"] == len(ref["actions"])
        assert e["episode_return"] == pytest.approx(ref["episode_return"], abs=1e-4)
        assert (e["success"], e["instructions_completed"]) == (ref["success"], ref["instructions_completed"])
    # the episodes are not trivial: they differ from each other, and (Near-Optimal) the meta controller's
    # interrupt for an enemy happened: -0.1 + 0.9 for transforming it
    assert len({tuple(e["actions"]) for e in got}) == episodes
    if enemy_aware:
        assert any(r == pytest.approx(0.8) for e in got for r in e["rewards"])
