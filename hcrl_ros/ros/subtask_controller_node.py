"""The subtask controller node: termination beta(s_t, g_{t-1}) on every observation, an action on every subtask.

    python -m hcrl_ros.ros.subtask_controller_node --ros-args -r __ns:=/hcrl -p policy:=expert

Subscribes (relative names, namespace default /hcrl):
  observation   hcrl_msgs/Observation       s_t; answered with `termination` (not when done=True)
  subtask       hcrl_msgs/SubtaskArguments  g_t from the meta controller; answered with `action`
Publishes:
  termination   hcrl_msgs/Termination       of the subtask in force (the one received last, g_{t-1})
  action        hcrl_msgs/Action            a_t for (s_t, g_t)

Parameters: policy (expert; see hcrl_ros/ros/policies.py), checkpoint ('' - for learned policies),
observers (0: passive subscribers of every round topic, e.g. a recorder), match_timeout (2.0: the first
answer of an episode waits up to this many seconds until its topic has 1 + observers matched subscribers),
compute_ahead (true: for a deterministic policy, compute the action for the subtask in force right after
publishing the termination, while the meta controller decides; used when the meta keeps that subtask, which
is exact because the policy is a pure function), status_period (5.0: seconds between status lines).
"""
from __future__ import annotations

import time

from rcl_interfaces.msg import ParameterDescriptor

import hcrl_msgs.msg as M
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.node_common import RoundNode, run_node
from hcrl_ros.ros.policies import make_subtask_policy
from hcrl_ros.ros.qos import ACTION_TOPIC, OBSERVATION_TOPIC, ROUND_QOS, SUBTASK_TOPIC, TERMINATION_TOPIC
from hcrl_ros.world.objects import ACTIONS
from hcrl_ros.world.tasks import subtask_name


class SubtaskControllerNode(RoundNode):
    def __init__(self, **kwargs):
        super().__init__("subtask_controller", **kwargs)
        ro = ParameterDescriptor(read_only=True)
        self.policy_name = str(self.declare_parameter("policy", "expert", ro).value)
        checkpoint = str(self.declare_parameter("checkpoint", "", ro).value)
        self.match_timeout = float(self.declare_parameter("match_timeout", 2.0, ro).value)
        self.min_subscribers = 1 + int(self.declare_parameter("observers", 0, ro).value)
        self.policy = make_subtask_policy(self.policy_name, {"checkpoint": checkpoint})

        self.termination_pub = self.create_publisher(M.Termination, TERMINATION_TOPIC, ROUND_QOS)
        self.action_pub = self.create_publisher(M.Action, ACTION_TOPIC, ROUND_QOS)
        self.create_subscription(M.Observation, OBSERVATION_TOPIC, self._on_observation, ROUND_QOS)
        self.create_subscription(M.SubtaskArguments, SUBTASK_TOPIC, self._on_subtask, ROUND_QOS)

        self.current: tuple[int, int] | None = None
        self.obs = None
        self.done = False
        self.answered = False
        self.prev_obs = None
        self.last_action: int | None = None
        self.subtask: tuple[int, int] | None = None
        self.episodes = 0
        self._term_msg, self._action_msg = M.Termination(), M.Action()
        # (key, subtask, answer) computed ahead for the subtask in force (policy.deterministic only)
        self.speculate = (bool(self.declare_parameter("compute_ahead", True, ro).value)
                          and bool(getattr(self.policy, "deterministic", False)))
        self._ahead = None
        self.ahead_hits = self.ahead_misses = 0
        self.get_logger().info(f"subtask controller ready: policy={self.policy_name}")

    def _resend_action(self, key) -> None:
        if key == self.current and self.answered:
            self._resend(self.action_pub, self._action_msg)

    def _resend_answers(self) -> None:
        if not self.done:
            self._resend(self.termination_pub, self._term_msg)
            if self.answered:
                self._resend(self.action_pub, self._action_msg)

    def _on_observation(self, msg) -> None:
        grid = self.accept_observation(msg, on_duplicate=self._resend_answers)
        if grid is None:
            return
        key = (msg.episode, msg.step)
        if self.current is None or key[0] != self.current[0]:
            self.policy.reset()
            self.prev_obs, prev_action, self.subtask = None, None, None
            self.episodes += 1
        else:
            self.prev_obs, prev_action = self.obs, (self.last_action if self.answered else None)
        self.current, self.obs, self.done, self.answered = key, grid, bool(msg.done), False
        self.last_action = None
        if self.done:
            return
        if self.subtask is None:
            probability, terminated = 0.0, False
        else:
            t0 = time.perf_counter()
            probability, terminated = self.policy.termination(self.prev_obs, grid, prev_action, self.subtask)
            self.compute["termination"].add(time.perf_counter() - t0)
        verb, target = self.subtask if self.subtask is not None else (None, None)
        self.publish_matched(self.termination_pub, C.termination_msg(
            key[0], key[1], verb, target, probability, terminated, stamp=self.stamp(), msg=self._term_msg))
        if self.speculate and self.subtask is not None:
            # While the meta controller decides: the action for the subtask in force (most rounds keep it).
            t0 = time.perf_counter()
            self._ahead = (key, self.subtask, self.policy.act(self.prev_obs, grid, self.subtask))
            self.compute["action_ahead"].add(time.perf_counter() - t0)

    def _on_subtask(self, msg) -> None:
        key = (msg.episode, msg.step)
        subtask = self.accept_answer(
            "subtask", msg, C.subtask_from_msg, answered=self.answered or self.done,
            state=f"{', answered' if self.answered else ''}{', done' if self.done else ''}",
            on_duplicate=self._resend_action)
        if subtask is None:
            return
        ahead, self._ahead = self._ahead, None
        if ahead is not None and ahead[0] == key and ahead[1] == subtask:
            action, probability, probabilities = ahead[2]
            self.ahead_hits += 1
        else:
            t0 = time.perf_counter()
            action, probability, probabilities = self.policy.act(self.prev_obs, self.obs, subtask)
            self.compute["action"].add(time.perf_counter() - t0)
            self.ahead_misses += ahead is not None
        self.subtask, self.answered, self.last_action = subtask, True, action
        self.count_round()
        self.publish_matched(self.action_pub, C.action_msg(
            key[0], key[1], action, probability, probabilities, stamp=self.stamp(), msg=self._action_msg))

    def status_line(self) -> str:
        sub = subtask_name(*self.subtask) if self.subtask else "none"
        act = ACTIONS[self.last_action] if self.last_action is not None else "-"
        return (f"episode {self.current[0] if self.current else '-'} step {self.current[1] if self.current else '-'}; "
                f"episodes {self.episodes} rounds {self.rounds}; subtask {sub} action {act}; "
                f"computed ahead {self.ahead_hits}/{self.rounds}; ignored: {self.reject.summary()}")

    def stats(self) -> dict:
        d = super().stats()
        d.update(rounds=self.rounds, episodes=self.episodes, policy=self.policy_name,
                 action_ahead={"hits": self.ahead_hits, "misses": self.ahead_misses})
        return d


def main(args=None) -> int:
    return run_node(SubtaskControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
