# What the environment node publishes after every reset and step (one lock-step round starts here).

uint8 NUM_CHANNELS=18  # 2D world: agent, block, water, then the 15 objects (hcrl_ros/world/objects.py CHANNELS)
uint8 GRID_SIZE=10     # 2D world: observation grid side; smaller maps sit in the top-left corner, blocks around

# Stamp (sim or wall time of the step) and frame_id "hcrl_grid".
std_msgs/Header header
# Id of the environment node's run (random at its start). With instructions_digest it binds the episode
# to its InstructionList: controllers accept a list only when both match (docs/design.md §2).
string run_id
# World of the episode: "original" or "forgiving" (the 2D grid world, paper 6.1-6.4) or "3d" (the 3D block
# world, paper 6.5; docs/design.md 8). It fixes what grid, the target ids and the action ids mean.
string world
# Episode number (counts resets of this environment, from 0).
uint32 episode
# Steps taken in this episode so far (0 right after reset).
uint32 step
# Number of observation channels C (NUM_CHANNELS).
uint8 channels
# Grid height H in cells.
uint8 height
# Grid width W in cells.
uint8 width
# Binary observation, C x H x W in row-major (C-contiguous) order: grid[(c * H + r) * W + col] is 0 or 1.
# 3D world: the map seen from above (the full state the experts plan on), 9 x 12 x 12: wall, the 7 block
# colours (hcrl_ros/world3d/blocks.py COLOURS order), agent.
uint8[] grid
# Side of the actual map inside the grid (2D: 7..10, cells outside it are blocks; 3D: 12, walls included).
uint8 map_size
# Row of the agent (0 = top/north).
uint8 agent_row
# Column of the agent (0 = left/west).
uint8 agent_col
# 3D world: where the agent looks, yaw 0 north, 1 east, 2 south, 3 west; pitch -1 down, 0 level, +1 up.
# Both 0 in the 2D world.
uint8 agent_yaw
int8 agent_pitch
# 3D world: the agent's first-person view, 64 x 64 rgb8, frame_id "hcrl_camera" (the same image is
# published on camera/image_raw for image tools). Empty (height and width 0) in the 2D world.
sensor_msgs/Image camera
# Reward of the step that led to this observation (0 after reset).
float32 reward
# Sum of rewards in this episode so far.
float32 episode_return
# True when the episode has ended (all instructions done or step limit reached).
bool done
# True when every instruction was done, in order, within the step limit.
bool success
# Number of instructions completed so far.
uint8 instructions_completed
# Length of the instruction list of this episode.
uint8 num_instructions
# Index of the current instruction; equals num_instructions when all are done.
uint8 current_instruction
# Text of the current instruction (e.g. "Pick up all milk"); empty when all are done.
string current_instruction_text
# Digest of this episode's InstructionList (split, kinds, objects, texts, max_steps): the first 16 hex digits
# of its SHA-256 (hcrl_ros/protocol.py InstructionList.digest).
string instructions_digest
