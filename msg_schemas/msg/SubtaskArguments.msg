# The meta controller's subtask for this step (g_t) and the state of its instruction memory pointer.

uint8 VERB_VISIT=0
uint8 VERB_PICK_UP=1
uint8 VERB_TRANSFORM=2

# Stamp of the decision; frame_id unused.
std_msgs/Header header
# Episode of the observation this answers.
uint32 episode
# Step of the observation this answers.
uint32 step
# Subtask verb id (VERB_* above; hcrl_ros/world/objects.py VERBS).
uint8 verb
# Subtask verb name (visit, pick_up, transform).
string verb_name
# Subtask target object id (hcrl_ros/world/objects.py OBJECTS).
uint8 target
# Subtask target object name (e.g. cow).
string target_name
# Argmax of the memory pointer distribution: index of the instruction attended to (-1 if none).
int16 pointer
# Full memory pointer distribution over the instruction list (empty for a scripted meta controller).
float32[] pointer_distribution
# The update decision c_t: true when the meta controller updated the subtask at this step.
bool update
# Probability of updating at this step (1.0 or 0.0 when deterministic, e.g. every-step or TA-off).
float32 update_probability
# Pointer shift chosen at this step: -1 (back), 0 (stay) or +1 (forward).
int8 shift
# Text of the instruction at the pointer (empty if the pointer is past the end).
string instruction_text
