# The primitive action chosen for this step by the acting policy (subtask controller, flat agent or expert).

uint8 NO_OP=0
uint8 MOVE_NORTH=1
uint8 MOVE_SOUTH=2
uint8 MOVE_WEST=3
uint8 MOVE_EAST=4
uint8 PICK_UP_NORTH=5
uint8 PICK_UP_SOUTH=6
uint8 PICK_UP_WEST=7
uint8 PICK_UP_EAST=8
uint8 TRANSFORM_NORTH=9
uint8 TRANSFORM_SOUTH=10
uint8 TRANSFORM_WEST=11
uint8 TRANSFORM_EAST=12
uint8 NUM_ACTIONS=13

# Stamp of the decision; frame_id unused.
std_msgs/Header header
# Episode of the observation this answers.
uint32 episode
# Step of the observation this answers (the environment applies it to get step + 1).
uint32 step
# Action id (constants above; hcrl_ros/world/objects.py ACTIONS).
uint8 action
# Action name (e.g. move_north).
string action_name
# Behaviour policy's probability of this action (for off-policy learning; 1.0 for a deterministic policy).
float32 probability
# Full distribution over the NUM_ACTIONS actions, in action-id order; empty if unknown.
float32[] probabilities
