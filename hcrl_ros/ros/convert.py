"""hcrl_msgs messages <-> the protocol's plain values (hcrl_ros.protocol) and NumPy grids, with range checks;
and the env node's picture as a sensor_msgs/Image (`image_msg`).

Every `*_from_msg` validates what a node is about to act on and raises `Rejected` (a ValueError) with a
one-line reason naming the field, its value and the allowed range: out-of-range ids (action 99, verb 7,
object 40), a grid of the wrong shape or values, mismatched instruction arrays, an instruction text that is
not the world's text of its kind and object, a run id or digest that is not 16 hex digits. Nodes catch
`Rejected`, count it and log it; they never crash on a bad message.

Every `*_msg` builder fills the names beside the ids (verb_name, target_name, action_name, instruction
texts) so that `ros2 topic echo` is readable. Builders take an optional message to refill in place (saves
constructing one per round) and a `stamp` (builtin_interfaces/Time); the header's frame_id is "hcrl_grid"
on observations and empty elsewhere.

The Observation's `world` fixes what the ids mean (docs/design.md §8): a `WorldSpec` (SPEC_2D for "original",
"forgiving" and "" (messages from before the field existed), SPEC_3D for "3d") gives the grid's shape, the
target names (2D objects or 3D colours) and the action names; the round builders and checks take one
(`spec=`, default SPEC_2D). A 3D observation decodes into an `Observation3D` (top-down grid, map, pose and
the first-person camera image), a 2D one into its grid.
"""
from __future__ import annotations

import numpy as np

import hcrl_msgs.msg as M
from sensor_msgs.msg import Image
from hcrl_ros.world.objects import GRID_SIZE, NUM_CHANNELS, NUM_OBJECTS, VERBS
from hcrl_ros.protocol import (
    ID_HEX_DIGITS, InstructionList, ObservationInfo, SubtaskDecision, TerminationInfo, is_hex_id,
)
from hcrl_ros.rounds.episodes import Seen
from hcrl_ros.rounds.spec import (  # noqa: F401 (the nodes read them as convert.*)
    SPEC_2D, SPEC_3D, WORLD_3D, Observation3D, Rejected, WorldSpec, subtask_text, world_spec,
)
from hcrl_ros.world.tasks import MAX_LIST_LENGTH, NUM_KINDS, Instruction
from hcrl_ros.world3d import blocks as B3
from hcrl_ros.world3d.render import IMAGE_SIZE, check_poses
from hcrl_ros.world3d.tasks import Instruction3D
from hcrl_ros.world3d.world import TOP_DOWN_CHANNELS, state_from_top_down, top_down_grid

NUM_VERBS = len(VERBS)
GRID_CELLS = NUM_CHANNELS * GRID_SIZE * GRID_SIZE
FRAME_ID = "hcrl_grid"
CAMERA_FRAME_ID = "hcrl_camera"  # the 3D world's first-person image (Observation.camera, camera/image_raw)


def _check_id(what: str, value: int, limit: int, names=None) -> int:
    value = int(value)
    if not 0 <= value < limit:
        known = f" ({', '.join(names)})" if names is not None and limit <= 16 else ""
        raise Rejected(f"{what} {value} out of range 0..{limit - 1}{known}")
    return value


def _check_hex_id(what: str, value: str) -> str:
    value = str(value)
    if not is_hex_id(value):
        raise Rejected(f"{what} {value!r} is not {ID_HEX_DIGITS} lowercase hex digits")
    return value


PROBABILITY_SLACK = 1e-5  # a learned pointer (float32 sums of products) may exceed 1 by an ulp or two


def _check_probability(what: str, value: float) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0 + PROBABILITY_SLACK:  # NaN fails both comparisons
        raise Rejected(f"{what} {value} outside 0..1")
    return value


def _check_probabilities(what: str, values, sizes: range) -> None:
    if len(values) not in sizes:
        raise Rejected(f"{what} has {len(values)} entries, expected {sizes.start}..{sizes.stop - 1}")
    for i, p in enumerate(values):
        _check_probability(f"{what}[{i}]", p)


def _check_name(what: str, name: str, expected: str) -> None:
    # the names beside the ids are what `ros2 topic echo` and a bag's reader show: they may be left empty
    # (`ros2 topic pub` with the ids only), not say something else
    if name and name != expected:
        shown = name if len(name) <= 40 else f"{name[:40]}... ({len(name)} characters)"
        raise Rejected(f"{what} {shown!r} does not match its id ({expected!r})")


def _stamp(msg, stamp):
    if stamp is not None:
        msg.header.stamp = stamp


def key_of(msg) -> tuple[int, int]:
    """(episode, step) of a round message."""
    return int(msg.episode), int(msg.step)


# ---------------------------------------------------------------- observation
def observation_msg(grid: np.ndarray, info: ObservationInfo, stamp=None, msg=None) -> M.Observation:
    """Observation from a [18, 10, 10] uint8 grid and its scalar fields."""
    msg = M.Observation() if msg is None else msg
    _stamp(msg, stamp)
    grid = np.ascontiguousarray(grid, dtype=np.uint8)
    if grid.shape != (NUM_CHANNELS, GRID_SIZE, GRID_SIZE):
        raise ValueError(f"observation grid shape {grid.shape}, expected {(NUM_CHANNELS, GRID_SIZE, GRID_SIZE)}")
    _fill_observation(msg, grid, info)
    return msg


def observation_3d_msg(cells: np.ndarray, agent, yaw: int, pitch: int, image: np.ndarray, info: ObservationInfo,
                       stamp=None, msg=None) -> M.Observation:
    """3D Observation (world "3d") of a map [12, 12] (cell codes), the agent's cell, yaw and pitch, and its
    first-person image [3, 64, 64] uint8: the top-down grid, the pose and `camera` (rgb8, frame_id hcrl_camera,
    the observation's stamp)."""
    msg = M.Observation() if msg is None else msg
    _stamp(msg, stamp)
    agent = np.asarray(agent, dtype=np.int64).reshape(1, 2)
    _fill_observation(msg, top_down_grid(np.asarray(cells)[None], agent)[0], info)
    msg.world, msg.agent_yaw, msg.agent_pitch = WORLD_3D, int(yaw), int(pitch)
    image = np.asarray(image, dtype=np.uint8)
    if image.shape != (3, IMAGE_SIZE, IMAGE_SIZE):
        raise ValueError(f"camera image shape {image.shape}, expected {(3, IMAGE_SIZE, IMAGE_SIZE)}")
    camera = msg.camera
    camera.header.stamp, camera.header.frame_id = msg.header.stamp, CAMERA_FRAME_ID
    camera.height = camera.width = IMAGE_SIZE
    camera.encoding, camera.is_bigendian, camera.step = "rgb8", 0, 3 * IMAGE_SIZE
    camera.data = np.ascontiguousarray(image.transpose(1, 2, 0)).tobytes()
    return msg


def _fill_observation(msg, grid: np.ndarray, info: ObservationInfo) -> None:
    msg.header.frame_id = FRAME_ID
    msg.episode, msg.step = info.episode, info.step
    msg.channels, msg.height, msg.width = grid.shape
    msg.grid = grid.tobytes()
    msg.map_size, msg.agent_row, msg.agent_col = info.map_size, info.agent_row, info.agent_col
    msg.reward, msg.episode_return = float(info.reward), float(info.episode_return)
    msg.done, msg.success = bool(info.done), bool(info.success)
    msg.instructions_completed, msg.num_instructions = info.instructions_completed, info.num_instructions
    msg.current_instruction = info.current_instruction
    msg.current_instruction_text = info.current_instruction_text
    msg.run_id, msg.instructions_digest = info.run_id, info.instructions_digest


def observation_binding(msg) -> tuple[str, str]:
    """(run_id, instructions_digest) of an Observation: the env's run and its episode's list."""
    return (_check_hex_id("observation run_id", msg.run_id),
            _check_hex_id("observation instructions_digest", msg.instructions_digest))


def observation_from_msg(msg):
    """What a policy reads of an Observation: the [18, 10, 10] uint8 grid of a 2D one (a read-only view of the
    message's buffer), an Observation3D of a 3D one."""
    if world_spec(msg.world) is SPEC_3D:
        return observation_3d_from_msg(msg)
    if msg.camera.height or msg.camera.width or len(msg.camera.data):
        raise Rejected(f"2D observation with a {msg.camera.height}x{msg.camera.width} camera image (must be empty)")
    if (msg.channels, msg.height, msg.width) != (NUM_CHANNELS, GRID_SIZE, GRID_SIZE):
        raise Rejected(f"observation shape {msg.channels}x{msg.height}x{msg.width}, "
                       f"expected {NUM_CHANNELS}x{GRID_SIZE}x{GRID_SIZE}")
    grid = np.frombuffer(msg.grid, dtype=np.uint8)
    if grid.size != GRID_CELLS:
        raise Rejected(f"observation grid has {grid.size} cells, expected {GRID_CELLS}")
    if grid.max() > 1:
        raise Rejected(f"observation grid value {int(grid.max())} is not binary")
    grid = grid.reshape(NUM_CHANNELS, GRID_SIZE, GRID_SIZE)
    if int(grid[0].sum()) != 1:
        raise Rejected(f"observation has {int(grid[0].sum())} agent cells, expected 1")
    _check_observation_fields(msg, grid)
    return grid


def camera_from_msg(image) -> np.ndarray:
    """[3, 64, 64] uint8 of a 3D camera image (sensor_msgs/Image): Rejected unless it is 64 x 64 rgb8 with
    every byte there."""
    size = IMAGE_SIZE
    if (image.height, image.width, image.encoding) != (size, size, "rgb8") or image.step != 3 * size:
        raise Rejected(f"camera image {image.height}x{image.width} {image.encoding!r} (step {image.step}), "
                       f"expected {size}x{size} 'rgb8' (step {3 * size})")
    data = np.frombuffer(bytes(image.data), dtype=np.uint8)
    if data.size != 3 * size * size:
        raise Rejected(f"camera image has {data.size} bytes, expected {3 * size * size}")
    return data.reshape(size, size, 3).transpose(2, 0, 1)


def observation_3d_from_msg(msg) -> Observation3D:
    """An Observation3D of a 3D Observation: the top-down grid (9 x 12 x 12, binary, one agent, at most one
    wall or block a cell), a pose inside the map on a floor cell, yaw 0..3, pitch -1..1, the camera image."""
    shape = (TOP_DOWN_CHANNELS, B3.GRID_SIZE, B3.GRID_SIZE)
    if (msg.channels, msg.height, msg.width) != shape:
        raise Rejected(f"3D observation shape {msg.channels}x{msg.height}x{msg.width}, "
                       f"expected {'x'.join(map(str, shape))}")
    grid = np.frombuffer(msg.grid, dtype=np.uint8)
    if grid.size != np.prod(shape):
        raise Rejected(f"3D observation grid has {grid.size} cells, expected {int(np.prod(shape))}")
    grid = grid.reshape(shape)
    try:
        cells, agent = state_from_top_down(grid)
        check_poses(cells[None], agent[None], np.array([msg.agent_yaw]), np.array([msg.agent_pitch]))
    except ValueError as err:
        raise Rejected(f"3D observation: {str(err).removeprefix('episode 0: ')}") from None
    if msg.map_size != B3.GRID_SIZE:
        raise Rejected(f"3D observation map_size {msg.map_size}, expected {B3.GRID_SIZE}")
    if (msg.agent_row, msg.agent_col) != tuple(agent):
        raise Rejected(f"observation agent at ({msg.agent_row}, {msg.agent_col}), "
                       f"its grid's at {tuple(agent.tolist())}")
    camera = camera_from_msg(msg.camera)
    _check_observation_fields(msg, grid, check_map=False)
    return Observation3D(grid, cells, agent, int(msg.agent_yaw), int(msg.agent_pitch), camera)


def _check_observation_fields(msg, grid: np.ndarray, check_map: bool = True) -> None:
    """The scalar fields of an Observation agree with its grid and with each other: a policy may read them
    (`check_map`: the 2D grid's map size and agent cell; a 3D observation's are checked by its decoder)."""
    if check_map:
        if not 1 <= msg.map_size <= GRID_SIZE:
            raise Rejected(f"observation map_size {msg.map_size} out of range 1..{GRID_SIZE}")
        row, col = divmod(int(np.argmax(grid[0])), GRID_SIZE)
        if (msg.agent_row, msg.agent_col) != (row, col):
            raise Rejected(f"observation agent at ({msg.agent_row}, {msg.agent_col}), its grid's at ({row}, {col})")
    if not 1 <= msg.num_instructions <= MAX_LIST_LENGTH:
        raise Rejected(f"observation num_instructions {msg.num_instructions} out of range 1..{MAX_LIST_LENGTH}")
    for name in ("current_instruction", "instructions_completed"):
        if getattr(msg, name) > msg.num_instructions:
            raise Rejected(f"observation {name} {getattr(msg, name)} > num_instructions {msg.num_instructions}")
    for name in ("reward", "episode_return"):
        if not np.isfinite(getattr(msg, name)):
            raise Rejected(f"observation {name} {getattr(msg, name)} is not finite")


def seen(elements) -> list[Seen]:
    """Observations (or an ObservationBatch's elements) as the round core takes them: decoded once accepted."""
    return [Seen(observation_info(o), o.world, lambda o=o: observation_from_msg(o)) for o in elements]


def observation_info(msg) -> ObservationInfo:
    return ObservationInfo(
        episode=int(msg.episode), step=int(msg.step), map_size=int(msg.map_size), agent_row=int(msg.agent_row),
        agent_col=int(msg.agent_col), reward=float(msg.reward), episode_return=float(msg.episode_return),
        done=bool(msg.done), success=bool(msg.success), instructions_completed=int(msg.instructions_completed),
        num_instructions=int(msg.num_instructions), current_instruction=int(msg.current_instruction),
        current_instruction_text=str(msg.current_instruction_text), run_id=str(msg.run_id),
        instructions_digest=str(msg.instructions_digest))


# ---------------------------------------------------------------- instruction list
def instruction_list_msg(instructions, episode: int, split: str, max_steps: int, run_id: str = "",
                         stamp=None) -> M.InstructionList:
    msg = M.InstructionList()
    _stamp(msg, stamp)
    msg.run_id, msg.episode, msg.split, msg.max_steps = run_id, episode, split, max_steps
    msg.kinds = bytes(i.kind for i in instructions)
    msg.objects = bytes(i.obj for i in instructions)
    msg.texts = [i.text for i in instructions]
    return msg


def _is_3d_list(kinds, objects, texts) -> bool:
    """Whether a list's texts are the 3D world's texts of its ids ('Visit red'): no 2D text names a colour, so
    the words tell the worlds apart (the list has no world field; its digest binds it to the observations)."""
    try:
        return len(texts) == len(kinds) and all(
            Instruction3D(int(k), int(o)).text == t for k, o, t in zip(kinds, objects, texts))
    except ValueError:
        return False


def instruction_list_from_msg(msg) -> InstructionList:
    """The InstructionList of a message, its ids and texts checked against the 2D world's, or the 3D world's
    where its texts are 3D ones."""
    kinds = np.frombuffer(bytes(msg.kinds), dtype=np.uint8).astype(np.int64)
    objects = np.frombuffer(bytes(msg.objects), dtype=np.uint8).astype(np.int64)
    if len(kinds) != len(objects):
        raise Rejected(f"instruction list has {len(kinds)} kinds but {len(objects)} objects")
    if not 1 <= len(kinds) <= MAX_LIST_LENGTH:
        raise Rejected(f"instruction list of length {len(kinds)}, expected 1..{MAX_LIST_LENGTH}")
    texts = tuple(str(t) for t in msg.texts)
    if not _is_3d_list(kinds, objects, texts):
        for i, (k, o) in enumerate(zip(kinds, objects)):
            _check_id(f"instruction {i}: kind", k, NUM_KINDS)
            _check_id(f"instruction {i}: object", o, NUM_OBJECTS)
        if len(texts) != len(kinds):
            raise Rejected(f"instruction list has {len(kinds)} kinds but {len(texts)} texts")
        for i, (k, o, text) in enumerate(zip(kinds, objects, texts)):
            # what a policy reads may be the ids or the words: a list whose words say something else is refused
            expected = Instruction(int(k), int(o)).text
            if text != expected:
                raise Rejected(f"instruction {i}: text {text!r} does not match kind {k}, object {o} ({expected!r})")
    if msg.max_steps < 1:
        raise Rejected(f"instruction list max_steps {msg.max_steps}, expected >= 1")
    run_id = _check_hex_id("instruction list run_id", msg.run_id)
    return InstructionList(int(msg.episode), str(msg.split), kinds, objects, texts, int(msg.max_steps), run_id)


# ---------------------------------------------------------------- termination
def termination_msg(episode: int, step: int, verb: int | None, target: int | None, probability: float,
                    terminated: bool, stamp=None, msg=None, spec: WorldSpec = SPEC_2D) -> M.Termination:
    """Termination of the subtask (verb, target) in force; verb None: no subtask in force yet (an episode's
    first step), sent with in_force false, verb and target 0 and empty names."""
    msg = M.Termination() if msg is None else msg
    _stamp(msg, stamp)
    msg.episode, msg.step = episode, step
    msg.in_force = verb is not None
    if verb is None:
        msg.verb, msg.target, msg.verb_name, msg.target_name = 0, 0, "", ""
    else:
        msg.verb, msg.target, msg.verb_name, msg.target_name = verb, target, VERBS[verb], spec.targets[target]
    msg.probability, msg.terminated = float(probability), bool(terminated)
    return msg


def termination_from_msg(msg, spec: WorldSpec = SPEC_2D) -> TerminationInfo:
    if not msg.in_force:
        if msg.verb or msg.target:
            raise Rejected(f"termination with no subtask in force names verb {msg.verb}, target {msg.target}")
        verb = target = None
    else:
        verb = _check_id("termination verb", msg.verb, NUM_VERBS, VERBS)
        target = _check_id("termination target", msg.target, len(spec.targets))
        _check_name("termination verb_name", msg.verb_name, VERBS[verb])
        _check_name("termination target_name", msg.target_name, spec.targets[target])
    p = _check_probability("termination probability", msg.probability)
    return TerminationInfo(int(msg.episode), int(msg.step), verb, target, p, bool(msg.terminated))


# ---------------------------------------------------------------- subtask arguments
def subtask_msg(episode: int, step: int, d: SubtaskDecision, stamp=None, msg=None,
                spec: WorldSpec = SPEC_2D) -> M.SubtaskArguments:
    msg = M.SubtaskArguments() if msg is None else msg
    _stamp(msg, stamp)
    msg.episode, msg.step = episode, step
    msg.verb, msg.verb_name = d.verb, VERBS[d.verb]
    msg.target, msg.target_name = d.target, spec.targets[d.target]
    msg.pointer = d.pointer
    msg.pointer_distribution = [float(x) for x in d.pointer_distribution]
    msg.update, msg.update_probability = bool(d.update), float(d.update_probability)
    msg.shift, msg.instruction_text = int(d.shift), d.instruction_text
    return msg


def subtask_from_msg(msg, spec: WorldSpec = SPEC_2D) -> tuple[int, int]:
    """(verb, target) of a SubtaskArguments message; its other fields are checked too (a bag's reader learns
    from them)."""
    verb = _check_id("subtask verb", msg.verb, NUM_VERBS, VERBS)
    target = _check_id("subtask target object" if spec is SPEC_2D else "subtask target colour", msg.target,
                       len(spec.targets))
    _check_name("subtask verb_name", msg.verb_name, VERBS[verb])
    _check_name("subtask target_name", msg.target_name, spec.targets[target])
    _check_probability("subtask update_probability", msg.update_probability)
    _check_probabilities("subtask pointer_distribution", msg.pointer_distribution, range(MAX_LIST_LENGTH + 1))
    if msg.shift not in (-1, 0, 1):
        raise Rejected(f"subtask shift {msg.shift}, expected -1, 0 or 1")
    return verb, target


# ---------------------------------------------------------------- action
def action_msg(episode: int, step: int, action: int, probability: float = 1.0, probabilities=(),
               stamp=None, msg=None, spec: WorldSpec = SPEC_2D) -> M.Action:
    msg = M.Action() if msg is None else msg
    _stamp(msg, stamp)
    msg.episode, msg.step = episode, step
    msg.action, msg.action_name = action, spec.actions[action]
    msg.probability = float(probability)
    msg.probabilities = [float(x) for x in probabilities]
    return msg


def action_from_msg(msg, spec: WorldSpec = SPEC_2D) -> int:
    """The action id of an Action message; its name and probabilities are checked too (a bag's reader learns
    off-policy from them)."""
    n = len(spec.actions)
    action = _check_id("action", msg.action, n)
    _check_name("action_name", msg.action_name, spec.actions[action])
    _check_probability("action probability", msg.probability)
    if len(msg.probabilities) not in (0, n):
        raise Rejected(f"action probabilities has {len(msg.probabilities)} entries, expected 0 or {n}")
    _check_probabilities("action probabilities", msg.probabilities, range(n + 1))
    return action


# ---------------------------------------------------------------- episode summary
SUMMARY_FIELDS = ("episode", "steps", "episode_return", "success", "aborted", "abort_reason",
                  "instructions_completed", "num_instructions", "split", "seed")


def summary_msg(*, episode: int, steps: int, episode_return: float, success: bool, aborted: bool = False,
                abort_reason: str = "", instructions_completed: int, num_instructions: int, split: str,
                seed: int, stamp=None) -> M.EpisodeSummary:
    msg = M.EpisodeSummary()
    _stamp(msg, stamp)
    msg.episode, msg.steps, msg.episode_return = episode, steps, float(episode_return)
    msg.success, msg.aborted, msg.abort_reason = bool(success), bool(aborted), abort_reason
    msg.instructions_completed, msg.num_instructions = instructions_completed, num_instructions
    msg.split, msg.seed = split, seed
    return msg


def summary_to_dict(msg) -> dict:
    d = {f: getattr(msg, f) for f in SUMMARY_FIELDS}
    d["episode_return"] = round(float(d["episode_return"]), 4)
    for f in ("episode", "steps", "instructions_completed", "num_instructions", "seed"):
        d[f] = int(d[f])
    d["success"], d["aborted"] = bool(d["success"]), bool(d["aborted"])
    return d


def stamp_seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


# ---------------------------------------------------------------- view
def image_msg(pixels: np.ndarray, stamp, frame_id: str = FRAME_ID) -> Image:
    """sensor_msgs/Image (rgb8) of a uint8 [H, W, 3] picture (hcrl_ros.world.render)."""
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise ValueError(f"picture shape {pixels.shape}, expected [H, W, 3]")
    msg = Image(height=pixels.shape[0], width=pixels.shape[1], encoding="rgb8", is_bigendian=0,
                step=3 * pixels.shape[1])
    msg.header.stamp, msg.header.frame_id = stamp, frame_id
    msg.data = pixels.tobytes()
    return msg
