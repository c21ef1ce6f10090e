"""The env node's world, chosen by its `world` parameter (hcrl_ros.options.WORLDS): the 2D grid world, original
or forgiving (docs/design.md §3), or the 3D block world (§8). An adapter makes the world of the node's
parameters, says what an episode's observation is and draws the view; rounds, goals, ids and digests are the
env node's, the same for every world.

A world's *state* is what its Observation is built from: the [18, 10, 10] grid in 2D; in 3D the map, the
agent's cell, yaw and pitch and the first-person image (`State3D`), the Observation then carrying the top-down
grid, the pose and the image as `camera` (docs/design.md §2).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hcrl_ros.options import WORLDS
from hcrl_ros.ros import convert as C
from hcrl_ros.world.objects import AGENT_CHANNEL, GRID_SIZE
from hcrl_ros.world.tasks import get_split, parse_instruction_list
from hcrl_ros.world.world import BatchedWorld, WorldConfig


def world_config(split: str, instructions: str = "", num_instructions: int = 0, max_steps: int = 0,
                 forgiving: bool = False) -> WorldConfig:
    """The 2D WorldConfig of the env node's parameters; ValueError with the reason when they don't make one."""
    get_split(split)
    fixed = tuple(parse_instruction_list(instructions)) if instructions.strip() else None
    return WorldConfig(split=split, instructions=fixed,
                       num_instructions=(int(num_instructions),) if num_instructions and fixed is None else None,
                       max_steps=int(max_steps) or None, forgiving=bool(forgiving))


class GridWorld:
    """The 2D grid world (BatchedWorld), unforgiving or forgiving."""
    spec = C.SPEC_2D
    camera = False  # no first-person image: no camera/image_raw

    def __init__(self, name: str):
        self.name = name
        self.forgiving = name == "forgiving"

    def config(self, split: str, instructions: str, num_instructions: int, max_steps: int) -> WorldConfig:
        return world_config(split, instructions, num_instructions, max_steps, self.forgiving)

    def new_world(self, config: WorldConfig, seed: int, pool_size: int | None = None, batch: int = 1) -> BatchedWorld:
        return BatchedWorld(batch, config, seed, pool_size=pool_size)

    def map_size(self, world, row: int = 0) -> int:
        return int(world.map_size[row])

    def state(self, world, row: int = 0):
        return world.obs[row]

    def terminal_state(self, world, info, row: int = 0):
        """(state, (agent row, agent column)) of the episode that ended in row `row` in the step just taken."""
        grid = info.terminal_observation[row]
        return grid, divmod(int(np.argmax(grid[AGENT_CHANNEL])), GRID_SIZE)

    def observation_msg(self, grid, info, stamp, msg):
        return C.observation_msg(grid, info, stamp=stamp, msg=msg)

    def draw(self, obs_msg, instructions, max_steps: int) -> np.ndarray:
        """view/image: the drawing of `hcrl render` (world/render.py)."""
        from hcrl_ros.world.render import observation_frame, render_frame

        return render_frame(observation_frame(obs_msg, instructions, max_steps))


class State3D(NamedTuple):
    cells: np.ndarray   # [12, 12] cell codes (world3d/blocks.py)
    agent: np.ndarray   # (row, column)
    yaw: int
    pitch: int
    image: np.ndarray   # [3, 64, 64] uint8, the first-person view


class BlockWorld:
    """The 3D block world (BatchedWorld3D)."""
    spec = C.SPEC_3D
    camera = True

    def __init__(self, name: str = C.WORLD_3D):
        self.name = name

    def config(self, split: str, instructions: str, num_instructions: int, max_steps: int):
        from hcrl_ros.world3d.tasks import parse_instruction_list as parse_3d
        from hcrl_ros.world3d.world import World3DConfig

        fixed = tuple(parse_3d(instructions)) if instructions.strip() else None
        return World3DConfig(split=split, instructions=fixed,
                             num_instructions=(int(num_instructions),) if num_instructions and fixed is None else None,
                             max_steps=int(max_steps) or None)

    def new_world(self, config, seed: int, pool_size: int | None = None):
        from hcrl_ros.world3d.world import BatchedWorld3D

        return BatchedWorld3D(1, config, seed, pool_size=pool_size)

    def map_size(self, world, row: int = 0) -> int:
        return world.cells.shape[1]

    def state(self, world, row: int = 0) -> State3D:
        return State3D(world.cells[row], world.agent[row], int(world.yaw[row]), int(world.pitch[row]), world.obs[row])

    def terminal_state(self, world, info, row: int = 0):
        agent = world.terminal_agent[row]
        state = State3D(world.terminal_cells[row], agent, int(world.terminal_yaw[row]),
                        int(world.terminal_pitch[row]), info.terminal_observation[row])
        return state, (int(agent[0]), int(agent[1]))

    def observation_msg(self, state: State3D, info, stamp, msg):
        return C.observation_3d_msg(*state, info, stamp=stamp, msg=msg)

    def draw(self, obs_msg, instructions, max_steps: int) -> np.ndarray:
        """view/image: the first-person image beside the top-down view and the list (world3d/picture.py)."""
        from hcrl_ros.world3d.picture import frame

        o = C.observation_3d_from_msg(obs_msg)
        outcome = ("success" if obs_msg.success else "timeout") if obs_msg.done else None
        return frame(o.camera, o.cells, o.agent, o.yaw, instructions, int(obs_msg.current_instruction),
                     int(obs_msg.step), float(obs_msg.episode_return), outcome)


def world_adapter(name: str):
    """The adapter of a `world` parameter value (one of WORLDS)."""
    if name not in WORLDS:
        raise ValueError(f"unknown world {name!r} (known: {', '.join(WORLDS)})")
    return BlockWorld(name) if name == C.WORLD_3D else GridWorld(name)
