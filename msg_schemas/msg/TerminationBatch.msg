# The subtask controller's answer to an ObservationBatch: one Termination per observation it accepted, each
# as in the single protocol (keyed by its own episode and step). Elements it rejected have none.

std_msgs/Header header
Termination[] terminations
