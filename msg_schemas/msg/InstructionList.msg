# The instruction list of an episode; published latched (transient local) once per episode.

uint8 KIND_VISIT=0
uint8 KIND_PICK_UP=1
uint8 KIND_TRANSFORM=2
uint8 KIND_PICK_UP_ALL=3
uint8 KIND_TRANSFORM_ALL=4

# Stamp of the episode's reset.
std_msgs/Header header
# Id of the environment node's run that published it (as in its Observations).
string run_id
# Episode this list belongs to.
uint32 episode
# Task split the list was drawn from (train, validation, test1..test4).
string split
# Instruction kind ids, one per instruction (KIND_* above; hcrl_ros/world/tasks.py INSTRUCTION_KINDS).
uint8[] kinds
# Target object ids, one per instruction (hcrl_ros/world/objects.py OBJECTS).
uint8[] objects
# Instruction texts, one per instruction (e.g. "Transform cow").
string[] texts
# Step limit of the episode (the split's, Table 8).
uint16 max_steps
