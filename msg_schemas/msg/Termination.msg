# The subtask controller's termination prediction beta(s_t, g_{t-1}) for the subtask in force.

uint8 VERB_VISIT=0
uint8 VERB_PICK_UP=1
uint8 VERB_TRANSFORM=2

# Stamp of the prediction; frame_id unused.
std_msgs/Header header
# Episode of the observation this answers.
uint32 episode
# Step of the observation this answers.
uint32 step
# Whether a subtask is in force: false at an episode's first step, before the meta controller's first
# decision (verb and target are then 0 and their names empty).
bool in_force
# Verb id of the subtask this refers to (the previous step's subtask g_{t-1}).
uint8 verb
# Verb name of that subtask.
string verb_name
# Target object id of that subtask.
uint8 target
# Target object name of that subtask.
string target_name
# Predicted probability that the subtask is finished.
float32 probability
# The termination decision (probability thresholded or sampled).
bool terminated
