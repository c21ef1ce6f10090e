"""RGB rendering: image size and content, episodes to GIF, terminal frames, `hcrl render`."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from hcrl_ros.training.evaluation import make_agent
from hcrl_ros.world import render
from hcrl_ros.commands import render_commands
from hcrl_ros.world.tasks import parse_instruction_list
from hcrl_ros.world.world import BatchedWorld, WorldConfig

ROOT = Path(__file__).resolve().parents[1]


def test_render_rgb_size_and_extra_text():
    world = BatchedWorld(3, WorldConfig(split="test1"), seed=0)
    world.reset()
    image = render.render_rgb(world, 2)
    assert image.dtype == np.uint8 and image.shape == (*render.frame_size(), 3)
    with_text = render.render_rgb(world, 2, extra_text=["pointer 3", "update: yes", "termination 0.93"])
    assert with_text.shape == image.shape and not np.array_equal(with_text, image)
    assert not np.array_equal(render.render_rgb(world, 0), image)  # another episode, another picture


def test_object_types_look_distinct():
    colours = {tuple(c) for c in render.OBJECT_COLOURS.tolist()}
    assert len(colours) == len(render.OBJECT_COLOURS)
    assert len(set(render.OBJECT_LABELS)) == len(render.OBJECT_LABELS)


def test_episode_to_multi_frame_gif(tmp_path):
    world = BatchedWorld(1, WorldConfig(split="test1"), seed=1)
    world.reset()
    agent = make_agent("near-optimal", world, 0)
    frames, summary, last = render.play_episode(agent, world, max_steps=6, reset=False)
    assert len(frames) == 7 and not summary["finished"] and summary["steps"] == 6
    path = render.save_gif(frames, tmp_path / "e.gif", fps=10)
    with Image.open(path) as im:
        assert im.n_frames == 7
        assert im.size == (render.WIDTH, render.HEIGHT)
        im.seek(3)
        assert np.asarray(im.convert("RGB")).shape == frames[0].shape


def test_terminal_frame_of_a_finished_episode():
    frames, summary, last, world = render_commands.record_episode("near-optimal", "train", 0, instructions="Visit cow")
    assert summary["finished"] and summary["success"] and last.outcome == "success"
    assert last.current_instruction == 1 and last.step == summary["steps"] == len(frames) - 1
    # The rebuilt world shows exactly the terminal observation, for world-reading renderers.
    rebuilt = render.frame_to_world(last)
    np.testing.assert_array_equal(rebuilt.obs[0], last.obs)
    assert rebuilt.instruction_list(0) == parse_instruction_list("Visit cow")
    text = render.ansi_of(last)
    assert text is None or "Visit cow" in text


def test_cli_render_writes_a_gif(tmp_path):
    out = tmp_path / "episode.gif"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", "hcrl_ros.cli", "render", "--agent", "near-optimal", "--split", "test1",
                        "--seed", "0", "--out", str(out), "--max-steps", "4", "--fps", "5"],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    with Image.open(out) as im:
        assert im.n_frames == 5
