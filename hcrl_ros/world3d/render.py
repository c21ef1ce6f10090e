"""First-person images of the 3D block world, batched, with exact occlusion (docs/design.md §8).

The scene: unit cubes (walls, coloured blocks) standing on a floor checkered by cell parity, under a sky;
the eye at the centre of the agent's cell, half a cube high, a pinhole camera with a 90-degree field of view
(so a block in front fills the image), pitched by 0 or +/-45 degrees. A cube face is shaded by its axis
(north/south faces lighter than east/west ones) so that corners read.

`BatchRenderer` is the fast one. A ray's path through the grid, relative to the agent's cell, depends only
on the pose (yaw, pitch), never on where the agent stands; so for each of the 12 poses the renderer keeps,
once, every pixel's ordered list of the cells its ray passes through before it leaves the cubes' height
(deduplicated into ray classes: many pixels share a list), and a frame is one gather of those cells'
contents, a first-hit `argmax`, and a palette lookup. `reference_render` is the slow, obviously-correct
one: every ray is intersected with the box of every non-empty cell and the nearest box wins. The two share
only the camera (`pixel_rays`) and a test holds them equal on every pose.
"""
from __future__ import annotations

import functools

import numpy as np

from .blocks import EMPTY, GRID_SIZE, WALL, NUM_CELL_CODES, NUM_YAWS, PITCH_DEGREES, PITCHES, YAW_OFFSETS

G = GRID_SIZE
IMAGE_SIZE = 64
EYE_HEIGHT = 0.5
PADDED = 3 * G  # the map sits in the middle of a padded grid, so every ray offset lands inside it
# Pixel codes: sky, floor on an even / odd cell, then (cell code - 1) * 2 + face axis + FIRST_FACE_CODE.
SKY, FLOOR_EVEN, FLOOR_ODD, FIRST_FACE_CODE = 0, 1, 2, 3
NUM_PIXEL_CODES = FIRST_FACE_CODE + 2 * (NUM_CELL_CODES - 1)

_SKY_RGB, _FLOOR_RGB = (150, 200, 240), ((110, 110, 100), (90, 90, 82))
_CELL_RGB = (  # WALL, then the block colours in blocks.COLOURS order
    (160, 160, 160), (220, 40, 40), (40, 80, 230), (40, 190, 60), (240, 220, 40), (140, 90, 40), (150, 60, 190),
    (30, 30, 30))


def _palette() -> np.ndarray:
    """uint8 [NUM_PIXEL_CODES, 3]; east/west faces at 70% of the north/south ones."""
    rgb = [_SKY_RGB, *_FLOOR_RGB]
    for colour in _CELL_RGB:
        rgb += [colour, tuple(int(round(0.7 * x)) for x in colour)]
    return np.array(rgb, dtype=np.uint8)


PALETTE = _palette()
PALETTE_BY_CHANNEL = np.ascontiguousarray(PALETTE.T)  # [3, codes]


def pose_index(yaw, pitch):
    """The pose number 0..11 of yaw 0..3 and pitch -1..1."""
    return np.asarray(yaw) * len(PITCHES) + (np.asarray(pitch) - PITCHES[0])


def pixel_rays(yaw: int, pitch: int, size: int = IMAGE_SIZE) -> np.ndarray:
    """float64 [size * size, 3]: each pixel's ray direction (row, column, height), row-major from top-left."""
    forward = np.array([*YAW_OFFSETS[yaw], 0.0])
    right = np.array([*YAW_OFFSETS[(yaw + 1) % NUM_YAWS], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    phi = np.deg2rad(PITCH_DEGREES * pitch)
    forward, up = np.cos(phi) * forward + np.sin(phi) * up, -np.sin(phi) * forward + np.cos(phi) * up
    centres = (2 * np.arange(size) + 1) / size - 1  # tan of each pixel centre's angle, 90-degree field of view
    u = np.tile(centres, size)            # left to right
    v = -np.repeat(centres, size)         # top to bottom
    return forward + u[:, None] * right + v[:, None] * up


def _slab_exit(d_z: np.ndarray) -> np.ndarray:
    """Ray parameter where each ray leaves the cubes' height 0..1 (never horizontal: see pixel_rays)."""
    return np.where(d_z > 0, (1.0 - EYE_HEIGHT) / d_z, (0.0 - EYE_HEIGHT) / d_z)


def _box_entry(rel_row, rel_col, rays):
    """(enter, leave, axis) of each ray with the unit column whose low corner is at (rel_row, rel_col) from
    the eye, horizontally. axis 0: entered through a north/south face, 1: east/west. Broadcasts."""
    with np.errstate(divide="ignore", invalid="ignore"):
        near, far = [], []
        for lo, d in ((rel_row, rays[..., 0]), (rel_col, rays[..., 1])):
            t1, t2 = lo / d, (lo + 1.0) / d
            inside = (lo < 0) & (lo + 1.0 > 0)  # a ray parallel to the slab is in it forever or never
            near.append(np.where(d == 0, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2)))
            far.append(np.where(d == 0, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2)))
    enter = np.maximum(near[0], near[1])
    return enter, np.minimum(far[0], far[1]), (near[1] > near[0]).astype(np.int64)


def _floor_cell(rays):
    """(row, column) offset from the agent's cell of the floor cell each downward ray meets."""
    t = (0.0 - EYE_HEIGHT) / rays[:, 2]
    return np.floor(0.5 + t * rays[:, 0]).astype(np.int64), np.floor(0.5 + t * rays[:, 1]).astype(np.int64)


@functools.lru_cache(maxsize=None)
def _pose_tables(size: int) -> list[dict]:
    """The ray classes of the 12 poses, built once per process (a few seconds)."""
    return [_pose_table(yaw, pitch, size) for yaw in range(NUM_YAWS) for pitch in PITCHES]


def _pose_table(yaw: int, pitch: int, size: int) -> dict:
    rays = pixel_rays(yaw, pitch, size)
    d = np.arange(-(G - 2), G - 1)  # the agent stands inside the ring, so no cell is further off
    rel_row, rel_col = (x.reshape(-1) for x in np.meshgrid(d, d, indexing="ij"))
    own = (rel_row == 0) & (rel_col == 0)
    rel_row, rel_col = rel_row[~own], rel_col[~own]
    enter, leave, axis = _box_entry(rel_row[None] - 0.5, rel_col[None] - 0.5, rays[:, None])  # [P, cells]
    passes = (enter < leave) & (enter < _slab_exit(rays[:, 2])[:, None]) & (leave > 0)
    length = int(passes.sum(1).max())
    order = np.argsort(np.where(passes, enter, np.inf), axis=1, kind="stable")[:, :length]  # nearest first
    valid = np.take_along_axis(passes, order, 1)
    cell = np.where(valid, order, -1)
    face = np.where(valid, np.take_along_axis(axis, order, 1), 0)
    floor_row, floor_col = _floor_cell(rays)
    background = np.where(rays[:, 2] > 0, -1, (floor_row + floor_col) & 1)  # -1 sky, else floor parity
    # Pixels with the same cell list, faces and background are one ray class: computed once per frame.
    keys, pixel_class = np.unique(np.concatenate([cell, face, background[:, None]], 1), axis=0,
                                  return_inverse=True)
    cell, face = keys[:, :length], keys[:, length: 2 * length]
    # Unused list slots point at the agent's own cell (offset 0), which is always empty.
    offset = np.where(cell >= 0, rel_row[cell] * PADDED + rel_col[cell], 0)
    return {"offset": offset, "face": face, "background": keys[:, -1], "pixel_class": pixel_class.reshape(-1)}


class BatchRenderer:
    """Renders [B, 3, S, S] uint8 first-person images from (cells [B, G, G], agent [B, 2], yaw [B], pitch [B]).
    Poses are not checked here (the world keeps them valid; see `check_poses`)."""

    def __init__(self, size: int = IMAGE_SIZE):
        self.size = size
        self._poses = _pose_tables(size)

    @property
    def num_ray_classes(self) -> list[int]:
        return [len(t["offset"]) for t in self._poses]

    def render(self, cells, agent, yaw, pitch) -> np.ndarray:
        cells, agent = np.asarray(cells), np.asarray(agent, dtype=np.int64)
        yaw, pitch = np.asarray(yaw, dtype=np.int64), np.asarray(pitch, dtype=np.int64)
        n, S, P = len(cells), self.size, PADDED
        padded = np.zeros((n, P, P), dtype=np.int8)
        padded[:, G: 2 * G, G: 2 * G] = cells
        flat = padded.reshape(-1)
        base = np.arange(n) * P * P + (agent[:, 0] + G) * P + agent[:, 1] + G
        parity = (agent[:, 0] + agent[:, 1]) & 1
        out = np.empty((n, 3, S * S), dtype=np.uint8)
        pose = pose_index(yaw, pitch)
        for p in np.unique(pose):
            rows = np.flatnonzero(pose == p)
            t = self._poses[p]
            contents = flat[base[rows, None, None] + t["offset"]]                 # [k, classes, length]
            first = (contents != EMPTY).argmax(2)                                   # [k, classes]
            code = np.take_along_axis(contents, first[..., None], 2)[..., 0].astype(np.int64)
            face = np.take_along_axis(t["face"][None], first[..., None], 2)[..., 0]
            bg = t["background"]
            sky_or_floor = np.where(bg < 0, SKY, FLOOR_EVEN + ((bg + parity[rows, None]) & 1))
            code = np.where(code != EMPTY, FIRST_FACE_CODE + 2 * (code - 1) + face, sky_or_floor)
            rgb = PALETTE_BY_CHANNEL[:, code].transpose(1, 0, 2)                    # [k, 3, classes]
            out[rows] = np.take(rgb, t["pixel_class"], axis=2)
        return out.reshape(n, 3, S, S)


def reference_render(cells, agent, yaw, pitch, size: int = IMAGE_SIZE) -> np.ndarray:
    """The slow reference: per image, every pixel's ray against the box of every non-empty cell; the
    nearest entry wins, else the floor or sky. [B, 3, S, S] uint8."""
    out = np.empty((len(cells), 3, size, size), dtype=np.uint8)
    for b in range(len(cells)):
        rays = pixel_rays(int(yaw[b]), int(pitch[b]), size)
        eye_row, eye_col = agent[b, 0] + 0.5, agent[b, 1] + 0.5
        slab = _slab_exit(rays[:, 2])
        nearest = np.full(len(rays), np.inf)
        code = np.full(len(rays), -1, dtype=np.int64)
        for r, c in np.argwhere(np.asarray(cells[b]) != EMPTY):
            enter, leave, axis = _box_entry(r - eye_row, c - eye_col, rays)
            hit = (enter < leave) & (enter < slab) & (leave > 0) & (enter < nearest)
            nearest[hit] = enter[hit]
            code[hit] = FIRST_FACE_CODE + 2 * (int(cells[b][r, c]) - 1) + axis[hit]
        floor_row, floor_col = _floor_cell(rays)
        floor = FLOOR_EVEN + ((floor_row + agent[b, 0] + floor_col + agent[b, 1]) & 1)
        code = np.where(code >= 0, code, np.where(rays[:, 2] > 0, SKY, floor))
        out[b] = PALETTE[code].reshape(size, size, 3).transpose(2, 0, 1)
    return out


def check_poses(cells: np.ndarray, agent: np.ndarray, yaw: np.ndarray, pitch: np.ndarray) -> None:
    """ValueError naming the first bad pose: the agent outside the map's inside or not on an empty cell, yaw
    outside 0..3, pitch outside -1..1; or a map whose outer ring is not all walls (rays must end there)."""
    n = len(agent)
    ring = np.ones((G, G), dtype=bool)
    ring[1:-1, 1:-1] = False
    for i in np.flatnonzero((np.asarray(cells)[:, ring] != WALL).any(1))[:1]:
        raise ValueError(f"episode {i}: the map's outer ring must be walls")
    inside = (agent >= 1).all(1) & (agent <= G - 2).all(1)
    for i in np.flatnonzero(~inside)[:1]:
        raise ValueError(f"episode {i}: agent at {tuple(agent[i].tolist())} is outside the map's inside 1..{G - 2}")
    on = np.asarray(cells)[np.arange(n), agent[:, 0], agent[:, 1]]
    for i in np.flatnonzero(on != EMPTY)[:1]:
        raise ValueError(f"episode {i}: agent at {tuple(agent[i].tolist())} stands on a non-empty cell (code {on[i]})")
    for i in np.flatnonzero((yaw < 0) | (yaw >= NUM_YAWS))[:1]:
        raise ValueError(f"episode {i}: yaw {yaw[i]} outside 0..{NUM_YAWS - 1}")
    for i in np.flatnonzero((pitch < PITCHES[0]) | (pitch > PITCHES[-1]))[:1]:
        raise ValueError(f"episode {i}: pitch {pitch[i]} outside {PITCHES[0]}..{PITCHES[-1]}")
