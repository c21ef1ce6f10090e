# The meta controller's answer to an ObservationBatch: one SubtaskArguments per observation it accepted (and
# holds the termination and the instruction list of), each as in the single protocol.

std_msgs/Header header
SubtaskArguments[] subtasks
