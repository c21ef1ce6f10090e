"""Pictures of the 3D block world (as the paper's Figure 6): per frame, the agent's first-person image beside
a top-down view of the map and the instruction list; `play_expert` records an expert's episode, `save_gif`
writes it (docs/design.md §8). Needs Pillow (for the text), imported by this module only."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from .blocks import EMPTY, GRID_SIZE, YAW_OFFSETS
from .render import PALETTE, FIRST_FACE_CODE, FLOOR_EVEN, FLOOR_ODD
from .tasks import Instruction3D

G = GRID_SIZE
SCALE = 3          # the first-person image, 64 -> 192 pixels
CELL = 16          # top-down pixels per cell: 12 cells -> 192 pixels
TEXT_WIDTH = 220
BACKGROUND, TEXT, DONE_TEXT, CURRENT = (250, 250, 250), (20, 20, 20), (150, 150, 150), (200, 40, 40)


def _font(size: int):
    path = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf"
    return ImageFont.truetype(path, size) if os.path.exists(path) else ImageFont.load_default()


def top_down(cells: np.ndarray, agent, yaw: int) -> np.ndarray:
    """uint8 [G * CELL, G * CELL, 3]: the map from above (cubes in their lit face colour, the floor
    checkered), the agent a white square with a dark mark on the side it faces."""
    floor = np.where((np.add.outer(np.arange(G), np.arange(G)) & 1) == 1, FLOOR_ODD, FLOOR_EVEN)
    code = np.where(cells == EMPTY, floor, FIRST_FACE_CODE + 2 * (cells.astype(np.int64) - 1))
    image = np.repeat(np.repeat(PALETTE[code], CELL, 0), CELL, 1)
    r, c = int(agent[0]) * CELL, int(agent[1]) * CELL
    image[r + 3: r + CELL - 3, c + 3: c + CELL - 3] = 255
    dr, dc = YAW_OFFSETS[yaw]
    mr, mc = r + CELL // 2 + dr * (CELL // 2 - 5), c + CELL // 2 + dc * (CELL // 2 - 5)
    image[mr - 2: mr + 2, mc - 2: mc + 2] = 20
    return image


def frame(image: np.ndarray, cells, agent, yaw, instructions: list[Instruction3D], current: int, step: int,
          episode_return: float, outcome: str | None = None) -> np.ndarray:
    """One picture: first-person image [3, 64, 64] | top-down view | the list (done ones grey, the current
    one marked)."""
    first_person = np.repeat(np.repeat(image.transpose(1, 2, 0), SCALE, 0), SCALE, 1)
    size = first_person.shape[0]
    canvas = Image.new("RGB", (2 * size + TEXT_WIDTH + 16, size + 38), BACKGROUND)
    canvas.paste(Image.fromarray(first_person), (4, 20))
    canvas.paste(Image.fromarray(top_down(cells, agent, yaw)), (size + 8, 20))
    draw = ImageDraw.Draw(canvas)
    small = _font(11)
    draw.text((4, 4), "first person", fill=TEXT, font=small)
    draw.text((size + 8, 4), "top-down", fill=TEXT, font=small)
    draw.text((4, size + 23), f"step {step}   return {episode_return:.1f}" + (f"   {outcome}" if outcome else ""),
              fill=TEXT, font=small)
    x, y = 2 * size + 14, 4
    for i, ins in enumerate(instructions):
        colour = DONE_TEXT if i < current else CURRENT if i == current else TEXT
        draw.text((x, y), f"{'>' if i == current else ' '} {i + 1:2d}. {ins.text}", fill=colour, font=small)
        y += 10.5
    return np.asarray(canvas)


def play_expert(world, expert, max_frames: int | None = None) -> tuple[list[np.ndarray], dict]:
    """Frames of row 0's episode from its start to its end. The last frame shows the final image with the map
    as it was before the last action (the world has reset that row by then)."""
    instructions = world.instruction_list(0)
    frames = [frame(world.obs[0], world.cells[0], world.agent[0], int(world.yaw[0]), instructions, 0, 0, 0.0)]
    while max_frames is None or len(frames) < max_frames:
        cells, agent, yaw = world.cells[0].copy(), world.agent[0].copy(), int(world.yaw[0])
        _, _, done, info = world.step(expert.act())
        current, step, ret = int(info.instructions_completed[0]), int(info.steps[0]), float(info.episode_return[0])
        if done[0]:
            outcome = "success" if info.success[0] else "timeout"
            frames.append(frame(info.terminal_observation[0], cells, agent, yaw, instructions, current, step, ret,
                                outcome))
            return frames, {"success": bool(info.success[0]), "steps": step, "reward": ret,
                            "instructions_completed": current, "num_instructions": len(instructions)}
        frames.append(frame(world.obs[0], world.cells[0], world.agent[0], int(world.yaw[0]), instructions, current,
                            step, ret))
    return frames, {"success": False, "steps": len(frames) - 1, "reward": float(world.episode_return[0]),
                    "instructions_completed": int(world.current_instruction[0]),
                    "num_instructions": len(instructions)}


def save_gif(frames: list[np.ndarray], path, fps: float = 4.0, hold_last_s: float = 2.0) -> Path:
    """An animated, looping GIF; one palette from the first and last frames, no dithering (small files)."""
    palette = Image.fromarray(np.concatenate([frames[0], frames[-1]], 0)).quantize(
        colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    ms = max(20, int(round(1000 / fps)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], loop=0,
                   duration=[ms] * (len(images) - 1) + [max(ms, int(hold_last_s * 1000))])
    return path
