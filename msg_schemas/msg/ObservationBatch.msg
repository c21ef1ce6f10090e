# What the environment node publishes after every step of a batch of episodes (its `batch` parameter > 1):
# one message per lock-step round of B episodes stepped together (docs/design.md §2, "Batched rounds").

# Stamp of the step (the elements carry the same stamp) and frame_id "hcrl_grid".
std_msgs/Header header
# One observation per episode of the batch that awaits its answers (termination, subtask, action), each
# filled exactly as the single protocol fills its Observation (own run_id, episode, step, digest); never done.
# The answers name their episode, so their order is free.
Observation[] observations
# The terminal observations (done = true) of the episodes that the step leading here ended; not answered,
# as a done Observation in the single protocol. Their next episodes, if any, are in `observations` (step 0).
Observation[] finished
