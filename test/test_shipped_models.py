"""The shipped models give the figures they gave when they were shipped: a short, seeded evaluation of each,
pinned (the code paths are deterministic for a seed), in float32 (what --precision auto picks on a CPU without
native bf16, such as these machines; on one with it auto would pick bf16, whose figures differ). A change that moves these numbers changed what the
models do: rerun the long figures of models/README.md before updating them."""
from __future__ import annotations

import json

import pytest

from hcrl_ros.cli import main


def _json_of(capsys, argv: list[str]) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_subtask_controller_on_unseen_subtasks_is_unchanged(capsys):
    got = _json_of(capsys, ["eval-subtask", "--checkpoint", "models/subtask_controller.pt", "--set", "unseen",
                            "--episodes", "60", "--seed", "3", "--json", "--precision", "fp32"])
    assert (got["reward"], got["success"], got["accuracy"]) == (pytest.approx(0.32833333333333337, abs=1e-12),
                                                                  1.0, 1.0)


@pytest.mark.parametrize("checkpoint, reward, steps", [
    ("models/meta_controller.pt", -3.4958333333333367, 47.166666666666664),
    ("models/meta_controller_ac.pt", -3.258333333333337, 49.791666666666664),
])
def test_meta_controller_on_test1_lists_is_unchanged(capsys, checkpoint, reward, steps):
    got = _json_of(capsys, ["eval", "--agent", "hierarchical", "--checkpoint", checkpoint,
                            "--split", "test1", "--episodes", "24", "--num-instructions", "5", "--seed", "3",
                            "--json", "--no-progress", "--precision", "fp32"])
    assert got["reward"] == pytest.approx(reward, abs=1e-9)
    assert (got["success"], got["steps"], got["instructions_completed"]) == (
        pytest.approx(23 / 24), pytest.approx(steps), pytest.approx(4.875))
