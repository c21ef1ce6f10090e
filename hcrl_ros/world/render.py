"""RGB rendering of one episode of the batched world (NumPy + Pillow), drawn for `hcrl render` (an animated GIF).

    image = render_rgb(world, row)                       # uint8 [H, W, 3], H, W = frame_size()
    image = render_rgb(world, row, extra_text=["pointer 3", "update: yes"])
    frames, summary = play_episode(agent, world)         # batch-1 world; the last frame is the terminal state

The picture is drawn from the observation channels (agent, block, water, 15 objects) plus the instruction
list, current_instruction, step and return, gathered in a `Frame`; `frame_of(world, row)` reads a live world,
`terminal_frame(...)` the final state of an episode that `step` has already reset (from
`info.terminal_observation`) and `observation_frame(msg, instructions, max_steps)` an Observation message (the
env node's `view/image` and `hcrl render --bag` draw those). Each object type has its own colour and a
two-letter label; blocks are dark, water blue with waves, the agent a navy ring (with an 'A' badge) around its
cell. The side panel lists the instructions: done ones greyed and struck through, the current one highlighted
with a marker.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from .objects import (
    ACTIONS, AGENT_CHANNEL, BLOCK_CHANNEL, ENEMY, FIRST_OBJECT_CHANNEL, GRID_SIZE, NUM_OBJECTS, OBJECTS, WATER_CHANNEL,
)
from .tasks import MAX_INSTRUCTIONS, Instruction

G = GRID_SIZE
CELL = 44
MARGIN = 12
GRID_PX = G * CELL
PANEL_X = MARGIN + GRID_PX + 18
PANEL_W = 320
LINE = 19
HEADER_LINES = 3
EXTRA_LINES = 5  # room kept for extra text (meta controller's pointer, update, termination, ...)
LEGEND_ROWS = 3
WIDTH = PANEL_X + PANEL_W + MARGIN
HEIGHT = max(MARGIN + GRID_PX + 10 + LEGEND_ROWS * 20 + MARGIN,
             MARGIN + HEADER_LINES * 22 + 10 + MAX_INSTRUCTIONS * LINE + 10 + EXTRA_LINES * 18 + MARGIN)

# Object colours (RGB) and labels, indexed by object id (objects.OBJECTS order).
OBJECT_STYLE: dict[str, tuple[tuple[int, int, int], str]] = {
    "cow": ((110, 70, 40), "Co"),
    "enemy": ((225, 25, 25), "EN"),
    "pig": ((250, 185, 200), "Pi"),
    "rock": ((150, 150, 150), "Ro"),
    "tree": ((40, 140, 55), "Tr"),
    "candy": ((150, 80, 220), "Ca"),
    "diamond": ((70, 215, 230), "Di"),
    "milk": ((236, 242, 252), "Mi"),
    "pork": ((180, 80, 70), "Po"),
    "wood": ((205, 155, 95), "Wo"),
    "box": ((240, 140, 30), "Bx"),
    "duck": ((255, 220, 40), "Du"),
    "egg": ((255, 243, 190), "Eg"),
    "heart": ((255, 90, 170), "He"),
    "stone": ((85, 92, 110), "St"),
}
assert tuple(OBJECT_STYLE) == OBJECTS
OBJECT_COLOURS = np.array([OBJECT_STYLE[o][0] for o in OBJECTS], dtype=np.uint8)
OBJECT_LABELS = tuple(OBJECT_STYLE[o][1] for o in OBJECTS)

BACKGROUND = (250, 250, 247)
FLOOR = (236, 234, 224)
GRID_LINE = (205, 202, 190)
BLOCK = (55, 55, 60)
BLOCK_EDGE = (95, 95, 100)
WATER = (110, 165, 230)
WAVE = (200, 225, 250)
AGENT = (20, 30, 110)
TEXT = (25, 25, 25)
DONE_TEXT = (165, 165, 165)
CURRENT_BAR = (255, 240, 160)
EXTRA_TEXT = (20, 70, 160)
SUCCESS = (20, 140, 40)
FAILURE = (200, 30, 30)
_PLAIN_COLOURS = (BACKGROUND, FLOOR, GRID_LINE, BLOCK, BLOCK_EDGE, WATER, WAVE, AGENT, TEXT, DONE_TEXT, CURRENT_BAR,
                  EXTRA_TEXT, SUCCESS, FAILURE, (255, 255, 255), (0, 0, 0))


@lru_cache(maxsize=None)
def _font(size: int, bold: bool = False):
    for name in (("DejaVuSans-Bold.ttf" if bold else "DejaVuSans.ttf"),):
        for folder in ("/usr/share/fonts/truetype/dejavu", "/usr/share/fonts/TTF", "/usr/share/fonts/dejavu"):
            path = os.path.join(folder, name)
            if os.path.exists(path):
                return ImageFont.truetype(path, size)
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: bitmap font, one size
        return ImageFont.load_default()


def frame_size() -> tuple[int, int]:
    """(height, width) of every image `render_rgb` returns."""
    return HEIGHT, WIDTH


# ------------------------------------------------------------------------------------------ frames
@dataclass
class Frame:
    """Everything one picture shows."""
    obs: np.ndarray                       # uint8 [18, G, G]
    instructions: list[Instruction]
    current_instruction: int                          # index of the current instruction (= number done)
    step: int
    max_steps: int
    episode_return: float
    last_reward: float | None = None
    outcome: str | None = None            # 'success' / 'timeout' on the terminal frame
    map_size: int = GRID_SIZE             # the map is the top-left map_size square (outside: blocks)
    extra_text: list[str] = field(default_factory=list)


def frame_of(world, row: int = 0, last_reward: float | None = None) -> Frame:
    """The current state of `row` of a BatchedWorld."""
    return Frame(obs=world.obs[row].copy(), instructions=world.instruction_list(row),
                 current_instruction=int(world.current_instruction[row]), step=int(world.steps[row]), max_steps=int(world.max_steps),
                 episode_return=float(world.episode_return[row]), last_reward=last_reward,
                 map_size=int(world.map_size[row]))


def terminal_frame(world, row: int, info, instructions: Sequence[Instruction], last_reward: float | None,
                   map_size: int = GRID_SIZE) -> Frame:
    """The final state of `row`'s episode that ended at the last `step` (already reset in the world): pass
    the episode's instruction list and map size, read before that step."""
    return Frame(obs=info.terminal_observation[row].copy(), instructions=list(instructions),
                 current_instruction=int(info.instructions_completed[row]), step=int(info.steps[row]),
                 max_steps=int(world.max_steps), episode_return=float(info.episode_return[row]),
                 last_reward=last_reward, outcome="success" if info.success[row] else "timeout",
                 map_size=int(map_size))


def observation_frame(observation, instructions: Sequence[Instruction], max_steps: int) -> Frame:
    """The state an Observation message shows (the env node's own, or one decoded from a bag: anything with
    its fields), with its episode's instruction list and step limit. Rewards are read as the float32 the
    message carries, so the env node's `view/image` and a drawing of the recorded message are the same."""
    grid = np.frombuffer(bytes(observation.grid), np.uint8).reshape(
        int(observation.channels), int(observation.height), int(observation.width))
    step, done = int(observation.step), bool(observation.done)
    return Frame(obs=grid, instructions=list(instructions), current_instruction=int(observation.current_instruction),
                 step=step, max_steps=int(max_steps), episode_return=float(np.float32(observation.episode_return)),
                 last_reward=None if step == 0 else float(np.float32(observation.reward)),
                 outcome=("success" if observation.success else "timeout") if done else None,
                 map_size=int(observation.map_size))


def frame_to_world(frame: Frame, config=None):
    """A BatchedWorld(1) in the state `frame` shows (for renderers that read a world, e.g. ansi.render_ansi)."""
    from .world import BatchedWorld, WorldConfig
    w = BatchedWorld(1, config or WorldConfig(max_steps=frame.max_steps), seed=0, pool_size=1)
    w.reset()
    obs = frame.obs
    objects = np.where(obs[FIRST_OBJECT_CHANNEL:].any(0), obs[FIRST_OBJECT_CHANNEL:].argmax(0), -1)
    w.obs[0] = obs
    w.objects[0] = objects
    w.block[0] = obs[BLOCK_CHANNEL].astype(bool)
    w.water[0] = obs[WATER_CHANNEL].astype(bool)
    w.agent[0] = np.unravel_index(int(obs[AGENT_CHANNEL].argmax()), (G, G))
    w.counts[0] = np.bincount(objects[objects >= 0].ravel(), minlength=NUM_OBJECTS)
    enemy = np.argwhere(objects == ENEMY)
    w.enemy_age[0] = 0 if len(enemy) else -1  # the age is not in the picture: a fresh enemy
    if len(enemy):
        w.enemy_pos[0] = enemy[0]
    w.instructions[0] = 0
    w.instructions[0, : len(frame.instructions)] = [(i.kind, i.obj) for i in frame.instructions]
    w.num_instructions[0] = len(frame.instructions)
    w.current_instruction[0] = frame.current_instruction
    w.steps[0] = frame.step
    w.episode_return[0] = frame.episode_return
    w.map_size[0] = frame.map_size
    w.max_steps = frame.max_steps
    return w


# ------------------------------------------------------------------------------------------ drawing
def _text_colour(rgb) -> tuple[int, int, int]:
    r, g, b = rgb
    return (0, 0, 0) if 0.299 * r + 0.587 * g + 0.114 * b > 140 else (255, 255, 255)


def _centered(draw: ImageDraw.ImageDraw, xy, text, font, fill):
    x, y = xy
    l, t, r, b = draw.textbbox((0, 0), text, font=font)
    draw.text((x - (r - l) / 2 - l, y - (b - t) / 2 - t), text, font=font, fill=fill)


def _draw_grid(draw: ImageDraw.ImageDraw, obs: np.ndarray):
    x0, y0 = MARGIN, MARGIN
    label_font = _font(15, bold=True)
    badge_font = _font(10, bold=True)
    block, water = obs[BLOCK_CHANNEL].astype(bool), obs[WATER_CHANNEL].astype(bool)
    objects = obs[FIRST_OBJECT_CHANNEL:]
    has_obj = objects.any(0)
    obj_id = objects.argmax(0)
    ar, ac = np.unravel_index(int(obs[AGENT_CHANNEL].argmax()), (G, G))
    for r in range(G):
        for c in range(G):
            x, y = x0 + c * CELL, y0 + r * CELL
            box = (x, y, x + CELL - 1, y + CELL - 1)
            if block[r, c]:
                draw.rectangle(box, fill=BLOCK)
                draw.line((x + 3, y + 3, x + CELL - 4, y + CELL - 4), fill=BLOCK_EDGE, width=1)
                draw.line((x + 3, y + CELL - 4, x + CELL - 4, y + 3), fill=BLOCK_EDGE, width=1)
                continue
            draw.rectangle(box, fill=WATER if water[r, c] else FLOOR, outline=GRID_LINE)
            if water[r, c]:
                for k in (0.32, 0.62):
                    yy = y + int(CELL * k)
                    pts = [(x + 4 + i * 6, yy + (2 if i % 2 else -2)) for i in range(7)]
                    draw.line(pts, fill=WAVE, width=2)
            if has_obj[r, c]:
                o = int(obj_id[r, c])
                colour = tuple(int(v) for v in OBJECT_COLOURS[o])
                inset = 4
                draw.rounded_rectangle((x + inset, y + inset, x + CELL - 1 - inset, y + CELL - 1 - inset), radius=7,
                                       fill=colour, outline=(40, 40, 40) if OBJECTS[o] != "enemy" else (120, 0, 0),
                                       width=1 if OBJECTS[o] != "enemy" else 3)
                _centered(draw, (x + CELL / 2, y + CELL / 2 + 1), OBJECT_LABELS[o], label_font, _text_colour(colour))
    # The agent: a ring around its cell, and a badge (a full disc when the cell holds no object).
    x, y = x0 + ac * CELL, y0 + ar * CELL
    draw.rectangle((x + 1, y + 1, x + CELL - 2, y + CELL - 2), outline=AGENT, width=4)
    if has_obj[ar, ac]:
        draw.ellipse((x - 3, y - 3, x + 15, y + 15), fill=AGENT, outline=(255, 255, 255), width=1)
        _centered(draw, (x + 6, y + 6), "A", badge_font, (255, 255, 255))
    else:
        draw.ellipse((x + 8, y + 8, x + CELL - 9, y + CELL - 9), fill=AGENT)
        _centered(draw, (x + CELL / 2, y + CELL / 2), "A", label_font, (255, 255, 255))


def _draw_legend(draw: ImageDraw.ImageDraw):
    font = _font(11)
    items = [(OBJECT_STYLE[o][0], OBJECT_STYLE[o][1], o) for o in OBJECTS]
    items += [(AGENT, "A", "agent"), (BLOCK, "", "block"), (WATER, "", "water")]
    per_row = 6
    col_w = GRID_PX // per_row
    y0 = MARGIN + GRID_PX + 10
    for i, (colour, label, name) in enumerate(items):
        x, y = MARGIN + (i % per_row) * col_w, y0 + (i // per_row) * 20
        draw.rounded_rectangle((x, y, x + 16, y + 16), radius=3, fill=colour, outline=(60, 60, 60))
        if label:
            _centered(draw, (x + 8, y + 8), label, _font(8, bold=True), _text_colour(colour))
        draw.text((x + 21, y + 1), name, font=font, fill=TEXT)


def _draw_panel(draw: ImageDraw.ImageDraw, f: Frame, extra_text: Sequence[str]):
    x, y = PANEL_X, MARGIN
    big, font, bold, small = _font(17, bold=True), _font(13), _font(13, bold=True), _font(12)
    n = len(f.instructions)
    draw.text((x, y), f"Step {f.step} / {f.max_steps}", font=big, fill=TEXT)
    if f.outcome:
        colour = SUCCESS if f.outcome == "success" else FAILURE
        text = "SUCCESS" if f.outcome == "success" else "TIME OUT"
        l, t, r, b = draw.textbbox((0, 0), text, font=big)
        draw.rounded_rectangle((x + PANEL_W - (r - l) - 14, y - 2, x + PANEL_W - 2, y + b + 3), radius=4, fill=colour)
        draw.text((x + PANEL_W - (r - l) - 8, y), text, font=big, fill=(255, 255, 255))
    y += 22
    last = "" if f.last_reward is None else f"   (last step {f.last_reward:+.2f})"
    draw.text((x, y), f"Return {f.episode_return:+.2f}{last}", font=font, fill=TEXT)
    y += 22
    draw.text((x, y), f"Instructions: {min(f.current_instruction, n)} of {n} done", font=font, fill=TEXT)
    y += 22 + 10
    # A list longer than the panel's MAX_INSTRUCTIONS lines shows a window that keeps the current one in view.
    first = min(max(0, f.current_instruction - 5), max(0, n - MAX_INSTRUCTIONS))
    for i, ins in enumerate(f.instructions[first: first + MAX_INSTRUCTIONS], start=first):
        yy = y + (i - first) * LINE
        number = f"{i + 1:>2}."
        if i < f.current_instruction:  # done
            draw.text((x + 18, yy), number, font=small, fill=DONE_TEXT)
            draw.text((x + 44, yy), ins.text, font=small, fill=DONE_TEXT)
            l, t, r, b = draw.textbbox((x + 44, yy), ins.text, font=small)
            draw.line((x + 44, (t + b) / 2 + 1, r, (t + b) / 2 + 1), fill=DONE_TEXT, width=1)
            draw.line([(x + 3, yy + 8), (x + 7, yy + 12), (x + 14, yy + 3)], fill=SUCCESS, width=2)  # tick
        elif i == f.current_instruction:  # current
            draw.rectangle((x - 2, yy - 2, x + PANEL_W - 2, yy + LINE - 3), fill=CURRENT_BAR)
            draw.polygon([(x + 2, yy + 1), (x + 2, yy + 13), (x + 12, yy + 7)], fill=FAILURE)
            draw.text((x + 18, yy), number, font=bold, fill=TEXT)
            draw.text((x + 44, yy), ins.text, font=bold, fill=TEXT)
        else:
            draw.text((x + 18, yy), number, font=small, fill=TEXT)
            draw.text((x + 44, yy), ins.text, font=small, fill=TEXT)
    y += MAX_INSTRUCTIONS * LINE + 10
    for i, line in enumerate(list(extra_text)[:EXTRA_LINES]):
        draw.text((x, y + i * 18), str(line), font=font, fill=EXTRA_TEXT)


@lru_cache(maxsize=1)
def _blank_with_legend() -> Image.Image:
    """The background and the legend, the same in every picture: drawn once (a third of a frame's cost)."""
    image = Image.new("RGB", (WIDTH, HEIGHT), BACKGROUND)
    _draw_legend(ImageDraw.Draw(image))
    return image


def render_frame(frame: Frame, extra_text: Sequence[str] | None = None) -> np.ndarray:
    image = _blank_with_legend().copy()
    draw = ImageDraw.Draw(image)
    _draw_grid(draw, frame.obs)
    _draw_panel(draw, frame, list(frame.extra_text) + list(extra_text or ()))
    return np.asarray(image)


def render_rgb(world, row: int = 0, extra_text: Sequence[str] | None = None) -> np.ndarray:
    """uint8 [H, W, 3] picture of episode `row` of a BatchedWorld (or of a `Frame`), extra text lines below
    the instruction list."""
    frame = world if isinstance(world, Frame) else frame_of(world, row)
    return render_frame(frame, extra_text)


# ------------------------------------------------------------------------------------------ episodes
def _agent_text(agent, actions, row: int = 0) -> list[str]:
    lines = []
    text = getattr(agent, "render_text", None)
    if text is not None:
        lines.extend(text(row))
    elif getattr(agent, "last_subtask", None) is not None:
        from .objects import VERBS
        verb, obj = agent.last_subtask
        lines.append(f"subtask: [{VERBS[int(verb[row])]}, {OBJECTS[int(obj[row])]}]")
    lines.append(f"action: {ACTIONS[int(actions[row])]}")
    return lines


def play_episode(agent, world, max_steps: int | None = None, reset: bool = True):
    """Play episode 0 of `world` (batch 1 is the intended use) with `agent`; returns (frames, summary, last):
    frames: list of uint8 images (the state before each action, with the agent's decision as extra text,
    then the terminal state); summary: dict of reward, success, steps, instructions_completed,
    num_instructions; last: the final `Frame` (see `frame_to_world`)."""
    if reset:
        world.reset()
        if hasattr(agent, "reset"):  # recurrent agents (the evaluation protocol of hcrl_ros.training)
            agent.reset(np.arange(world.num_envs))
    frames, last_reward = [], None
    instructions = world.instruction_list(0)
    map_size = int(world.map_size[0])
    summary = None
    limit = max_steps if max_steps is not None else world.max_steps
    for _ in range(limit):
        actions = agent.act(world)
        frame = frame_of(world, 0, last_reward)
        frames.append(render_frame(frame, _agent_text(agent, actions)))
        _, reward, done, info = world.step(actions)
        last_reward = float(reward[0])
        if done[0]:
            last = terminal_frame(world, 0, info, instructions, last_reward, map_size)
            summary = {"reward": last.episode_return, "success": bool(info.success[0]), "steps": last.step,
                       "instructions_completed": last.current_instruction, "num_instructions": len(instructions),
                       "finished": True}
            break
    else:
        last = frame_of(world, 0, last_reward)
        summary = {"reward": last.episode_return, "success": False, "steps": last.step,
                   "instructions_completed": last.current_instruction, "num_instructions": len(instructions),
                   "finished": False}
    frames.append(render_frame(last))
    return frames, summary, last


def save_gif(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float = 4.0, hold_last_s: float = 2.0):
    """Write an animated GIF (looping); the last frame stays `hold_last_s` seconds."""
    # One shared palette, no dithering: the frames differ only where something changed, which keeps the file
    # small (Pillow stores each frame's changed region) and the colours steady.
    swatch = np.array([[c for c in OBJECT_COLOURS.tolist()] + [list(c) for c in _PLAIN_COLOURS]], dtype=np.uint8)
    swatch = np.repeat(np.repeat(swatch, 8, 0), 8, 1)
    source = np.concatenate([frames[0], frames[-1], np.pad(swatch, ((0, 0), (0, WIDTH - swatch.shape[1]), (0, 0)),
                                                            mode="edge")], 0)
    palette = Image.fromarray(source).quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    ms = max(20, int(round(1000 / fps)))
    durations = [ms] * (len(images) - 1) + [max(ms, int(hold_last_s * 1000))]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0, optimize=False)
    return path


def ansi_of(frame: Frame) -> str | None:
    """The text picture of a frame (hcrl_ros.world.ansi), or None where that module is missing."""
    try:
        from . import ansi
    except ImportError:
        return None
    if hasattr(ansi, "render_observation"):
        return ansi.render_observation(frame.obs, frame.instructions, frame.current_instruction, map_size=frame.map_size,
                                       steps=frame.step, max_steps=frame.max_steps,
                                       episode_return=frame.episode_return)
    return ansi.render_ansi(frame_to_world(frame), 0)
