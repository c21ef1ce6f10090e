# One line per finished (or aborted) episode, published by the environment node.

# Stamp of the episode's end.
std_msgs/Header header
# Episode number.
uint32 episode
# Steps taken in the episode.
uint32 steps
# Sum of rewards of the episode.
float32 episode_return
# True when every instruction was done, in order, within the step limit.
bool success
# True when the episode was cut short by something other than the world (timeout of a node, shutdown).
bool aborted
# Why it was aborted (empty when not aborted).
string abort_reason
# Number of instructions completed.
uint8 instructions_completed
# Length of the instruction list.
uint8 num_instructions
# Task split of the episode (train, validation, test1..test4).
string split
# Seed the episode's world and instructions were generated from.
uint64 seed
