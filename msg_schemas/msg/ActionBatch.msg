# The subtask controller's answer to a SubtaskArgumentsBatch: one Action per subtask it accepted, each as in
# the single protocol. The env steps its batch once every episode's action has arrived.

std_msgs/Header header
Action[] actions
