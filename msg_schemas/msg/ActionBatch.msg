# The subtask controller's answer to a SubtaskArgumentsBatch: one element per subtask it accepted, each field
# an array whose element k means what the Action field of that name means for episode[k]. The env steps its
# batch once every episode's action has arrived.

std_msgs/Header header
uint32[] episode
uint32[] step
uint8[] action
string[] action_name
float32[] probability
# The policy's distribution over actions, Action.NUM_ACTIONS entries per element (element k's at
# k*NUM_ACTIONS), or empty when it gives none.
float32[] probabilities
