# The subtask controller's answer to an ObservationBatch: one element per observation it accepted, each field
# an array whose element k means what the Termination field of that name means for episode[k] (keyed by its
# own episode and step). Elements it rejected have none.

std_msgs/Header header
uint32[] episode
uint32[] step
bool[] in_force
uint8[] verb
string[] verb_name
uint8[] target
string[] target_name
float32[] probability
bool[] terminated
