# The meta controller's answer to an ObservationBatch: one element per observation it accepted (and holds the
# termination and the instruction list of), each field an array whose element k means what the
# SubtaskArguments field of that name means for episode[k].

std_msgs/Header header
uint32[] episode
uint32[] step
uint8[] verb
string[] verb_name
uint8[] target
string[] target_name
int16[] pointer
# Element k's pointer distribution is the next pointer_distribution_length[k] entries of
# pointer_distribution (0 for a scripted meta controller).
uint8[] pointer_distribution_length
float32[] pointer_distribution
bool[] update
float32[] update_probability
int8[] shift
string[] instruction_text
