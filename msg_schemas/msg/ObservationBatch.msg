# What the environment node publishes after every step of a batch of episodes (its `batch` parameter > 1):
# one message per lock-step round of B episodes stepped together (docs/design.md §2, "Batched rounds").
#
# Struct of arrays: element k of every per-episode array below is episode[k]'s observation, with the same
# meaning as the Observation field of that name (the grid: bytes k*C*H*W .. (k+1)*C*H*W - 1). One array per
# field instead of an Observation[] keeps the message's conversion to and from the wire a few copies of
# arrays rather than B nested messages (docs/experiments.md §12). The 2D worlds only (no pose, no camera).

# Stamp of the step (every element's) and frame_id "hcrl_grid".
std_msgs/Header header
# The env run and its world, as in every Observation: the same for all elements.
string run_id
string world
# Shape of each element's grid (channels x height x width, C-order).
uint8 channels
uint8 height
uint8 width

# Per episode: the elements with done false await their answers (termination, subtask, action); those with
# done true are the terminal observations of the episodes the step leading here ended (not answered, as a
# done Observation in the single protocol; their next episodes, if any, are elements at step 0). The answers
# name their episode, so the order is free.
uint32[] episode
uint32[] step
uint8[] grid
uint8[] map_size
uint8[] agent_row
uint8[] agent_col
float32[] reward
float32[] episode_return
bool[] done
bool[] success
uint8[] instructions_completed
uint8[] num_instructions
uint8[] current_instruction
string[] current_instruction_text
string[] instructions_digest
