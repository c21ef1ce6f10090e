"""The round core: what the env, meta controller and subtask controller nodes do with a round, without rclpy.

A round is one environment step of the communication protocol (docs/design.md §2): the env shows s_t, the
subtask controller answers with the termination b_t of the subtask in force, the meta controller with the
subtask g_t, the subtask controller with the action a_t. Every piece here works on the protocol dataclasses
(hcrl_ros.protocol) and on batches of episodes; the single protocol is a batch of one. The nodes
(hcrl_ros/ros/) declare parameters, make endpoints, convert messages and call these; tests drive them in-process.

    keys.py      how a message's (episode, step) stands to the round a party is in; the ignored-message counts
    env.py       the env's rounds: the rows of one world (one, or B batched), their episodes, infos and summaries
    episodes.py  the episodes a controller follows (one, or a batched env's many), joined and closed
    meta.py      the meta controller's rounds: instruction lists bound to episodes, terminations, decisions
    subtask.py   the subtask controller's rounds: terminations, subtasks, actions
    policies.py  the controllers' policies by name (scripted, expert, learned), batch in, batch out
"""
