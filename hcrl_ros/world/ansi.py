"""Text pictures of the grid world: `render_ansi` draws one episode, `parse_layout` reads a hand-drawn map.

One character per cell, the same in both directions:

    @ agent    # block    ~ water    . empty
    c cow   E enemy   p pig   r rock    t tree   y candy  d diamond  m milk
    k pork  w wood    b box   u duck    e egg    h heart  s stone

A cell holds at most one object; where the agent stands on an object or on water, the picture shows `@`
and the status line says what is under it. Only the map (its top-left `map_size` square) is drawn.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .objects import (
    AGENT_CHANNEL, BLOCK_CHANNEL, ENEMY, FIRST_OBJECT_CHANNEL, GRID_SIZE, NUM_OBJECTS, OBJECT_ID, OBJECTS,
    WATER_CHANNEL,
)
from .tasks import MAX_INSTRUCTIONS, MAX_LIST_LENGTH, Instruction, parse_instruction, parse_instruction_list

AGENT_CHAR, BLOCK_CHAR, WATER_CHAR, EMPTY_CHAR = "@", "#", "~", "."
OBJECT_CHARS: dict[str, str] = {
    "cow": "c", "enemy": "E", "pig": "p", "rock": "r", "tree": "t", "candy": "y", "diamond": "d",
    "milk": "m", "pork": "k", "wood": "w", "box": "b", "duck": "u", "egg": "e", "heart": "h", "stone": "s",
}
CHAR_OBJECT: dict[str, int] = {ch: OBJECT_ID[name] for name, ch in OBJECT_CHARS.items()}
assert len(CHAR_OBJECT) == NUM_OBJECTS and set(OBJECT_CHARS) == set(OBJECTS)
assert not set(CHAR_OBJECT) & {AGENT_CHAR, BLOCK_CHAR, WATER_CHAR, EMPTY_CHAR}


def _grid_chars(obs: np.ndarray, map_size: int) -> tuple[list[str], str | None]:
    """Rows of characters for one observation [18, G, G], and what the agent stands on (or None)."""
    obj = obs[FIRST_OBJECT_CHANNEL:]
    present = obj.any(0)
    which = obj.argmax(0)
    agent = obs[AGENT_CHANNEL].astype(bool)
    under = None
    lines = []
    for r in range(map_size):
        line = []
        for c in range(map_size):
            if agent[r, c]:
                line.append(AGENT_CHAR)
                here = [OBJECTS[which[r, c]]] if present[r, c] else []
                if obs[WATER_CHANNEL, r, c]:
                    here.append("water")
                under = " on ".join(here) if here else None
            elif obs[BLOCK_CHANNEL, r, c]:
                line.append(BLOCK_CHAR)
            elif present[r, c]:
                line.append(OBJECT_CHARS[OBJECTS[which[r, c]]])
            elif obs[WATER_CHANNEL, r, c]:
                line.append(WATER_CHAR)
            else:
                line.append(EMPTY_CHAR)
        lines.append("".join(line))
    return lines, under


def render_observation(obs, instructions: Sequence[Instruction], current_instruction: int, *, map_size: int = GRID_SIZE,
                       steps: int | None = None, max_steps: int | None = None,
                       episode_return: float | None = None) -> str:
    """The text picture of one observation [18, G, G] with its instruction list (the current one,
    index `current_instruction`, marked with `>`; done ones with `x`), the step count and the return so far."""
    obs = np.asarray(obs)
    lines, under = _grid_chars(obs, map_size)
    status = []
    if steps is not None:
        status.append(f"step {steps}" + (f"/{max_steps}" if max_steps is not None else ""))
    if episode_return is not None:
        status.append(f"reward {episode_return:+.2f}")
    if under is not None:
        status.append(f"agent on {under}")
    out = ["  ".join(status)] if status else []
    out += lines
    present = obs[FIRST_OBJECT_CHANNEL:, :map_size, :map_size].any((1, 2))  # under the agent too
    legend = [f"{AGENT_CHAR} agent", f"{BLOCK_CHAR} block", f"{WATER_CHAR} water"]
    legend += [f"{OBJECT_CHARS[name]} {name}" for o, name in enumerate(OBJECTS) if present[o]]
    out.append("legend: " + "  ".join(legend))
    out.append("instructions:")
    for i, ins in enumerate(instructions):
        mark = "x" if i < current_instruction else (">" if i == current_instruction else " ")
        out.append(f" {mark} {i + 1:2d}. {ins.text}")
    return "\n".join(out) + "\n"


def render_ansi(world, row: int = 0) -> str:
    """The text picture of episode `row` of a BatchedWorld: map, legend, instructions, step and return."""
    return render_observation(
        world.obs[row], world.instruction_list(row), int(world.current_instruction[row]), map_size=int(world.map_size[row]),
        steps=int(world.steps[row]), max_steps=int(world.max_steps),
        episode_return=float(world.episode_return[row]))


def parse_layout(layout: str | Sequence[str], instructions: str | Sequence[Instruction | str],
                 agent: tuple[int, int] | None = None, water: Sequence[tuple[int, int]] = ()):
    """One hand-drawn episode as `generation.Episodes` (length 1), for `BatchedWorld.load_episodes`.

    `layout`: rows of the characters above (a string with newlines, or a list of strings); the map size is
    the larger of its height and width, and every cell outside the drawing (inside the 10 x 10 grid) is a
    block. Exactly one `@`, unless `agent` (row, col) places the agent on a drawn cell (an object or water).
    `water`: cells that are water under a drawn object. `instructions`: '; '-separated text, or a sequence
    of `Instruction`s or texts.
    """
    from .generation import Episodes  # generation imports nothing from here; keep the import local anyway

    rows = layout.strip("\n").split("\n") if isinstance(layout, str) else list(layout)
    rows = [r.strip() for r in rows]
    size = max(len(rows), max(len(r) for r in rows))
    if not 1 <= size <= GRID_SIZE:
        raise ValueError(f"layout of size {size} does not fit the {GRID_SIZE} x {GRID_SIZE} grid")
    G = GRID_SIZE
    objects = np.full((G, G), -1, dtype=np.int8)
    block = np.ones((G, G), dtype=bool)
    water_map = np.zeros((G, G), dtype=bool)
    agents = []
    for r, line in enumerate(rows):
        for c, ch in enumerate(line):
            block[r, c] = ch == BLOCK_CHAR
            if ch == AGENT_CHAR:
                agents.append((r, c))
            elif ch == WATER_CHAR:
                water_map[r, c] = True
            elif ch in CHAR_OBJECT:
                objects[r, c] = CHAR_OBJECT[ch]
            elif ch not in (BLOCK_CHAR, EMPTY_CHAR):
                raise ValueError(f"layout row {r}: unknown character {ch!r} at column {c}")
    for r, c in water:
        if block[r, c]:
            raise ValueError(f"water at {(r, c)} is on a block")
        water_map[r, c] = True
    if agent is not None:
        agents.append(tuple(agent))
    if len(agents) != 1:
        raise ValueError(f"a layout needs exactly one agent, got {len(agents)} (draw '@' or pass agent=(r, c))")
    (ar, ac), = agents
    if not (0 <= ar < G and 0 <= ac < G) or block[ar, ac]:
        raise ValueError(f"agent at {(ar, ac)} is outside the map or on a block")
    if (objects == ENEMY).sum() > 1:
        raise ValueError("at most one enemy per episode")
    if isinstance(instructions, str):
        ins = parse_instruction_list(instructions)
    else:
        ins = [i if isinstance(i, Instruction) else parse_instruction(i) for i in instructions]
    if not 1 <= len(ins) <= MAX_LIST_LENGTH:
        raise ValueError(f"an instruction list holds 1..{MAX_LIST_LENGTH} instructions, got {len(ins)}")
    table = np.zeros((1, max(MAX_INSTRUCTIONS, len(ins)), 2), dtype=np.int64)
    table[0, : len(ins)] = [(i.kind, i.obj) for i in ins]
    return Episodes(objects=objects[None], block=block[None], water=water_map[None],
                    agent=np.array([[ar, ac]], dtype=np.int64), instructions=table,
                    num_instructions=np.array([len(ins)], dtype=np.int64),
                    map_size=np.array([size], dtype=np.int64))


__all__ = ["AGENT_CHAR", "BLOCK_CHAR", "CHAR_OBJECT", "EMPTY_CHAR", "OBJECT_CHARS", "WATER_CHAR", "parse_layout",
           "render_ansi", "render_observation"]
