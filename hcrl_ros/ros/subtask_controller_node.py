"""The subtask controller node: termination beta(s_t, g_{t-1}) on every observation, an action on every subtask.

    python -m hcrl_ros.ros.subtask_controller_node --ros-args -r __ns:=/hcrl -p policy:=expert

Subscribes (relative names, namespace default /hcrl):
  observation   hcrl_msgs/Observation       s_t; answered with `termination` (not when done=True)
  subtask       hcrl_msgs/SubtaskArguments  g_t from the meta controller; answered with `action` (one that
                                            comes before its observation s_t is kept until s_t arrives: a meta
                                            controller that decides early does not wait for the termination)
Publishes:
  termination   hcrl_msgs/Termination       of the subtask in force (the one received last, g_{t-1})
  action        hcrl_msgs/Action            a_t for (s_t, g_t)

A batched env (docs/design.md §2, "Batched rounds"): observation_batch is answered with one termination_batch,
subtask_batch with one action_batch, each element as above, the policy run once on the batch.

The rounds themselves (what is kept, what is ignored, the work ahead, a restarted controller's silence) are
the round core's, hcrl_ros/rounds/subtask.py; this node converts messages to and from it.

Parameters: policy, checkpoint, precision, device, match_timeout, startup_match_timeout, observers, compute_ahead,
status_period;
`ros2 param describe /hcrl/subtask_controller NAME` gives each one's type, range and meaning (declared in
SubtaskControllerNode.__init__, with its default). All are read-only but `status_period`.
"""
from __future__ import annotations

import hcrl_msgs.msg as M
from hcrl_ros.device import DEVICES, check_device_name as _device_name
from hcrl_ros.precision import PRECISIONS
from hcrl_ros.batches import ACTION_BATCH, OBSERVATION_BATCH, SUBTASK_BATCH, TERMINATION_BATCH
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.node_common import RoundNode, run_node
from hcrl_ros.ros.params import declare
from hcrl_ros.ros.qos import (
    ACTION_BATCH_TOPIC, ACTION_TOPIC, OBSERVATION_BATCH_TOPIC, OBSERVATION_TOPIC, ROUND_QOS, SUBTASK_BATCH_TOPIC,
    SUBTASK_TOPIC, TERMINATION_BATCH_TOPIC, TERMINATION_TOPIC,
)
from hcrl_ros.rounds.policies import SUBTASK_POLICIES, WorldPolicies, make_subtask_policy
from hcrl_ros.rounds.subtask import SubtaskRounds


class SubtaskControllerNode(RoundNode):
    def __init__(self, **kwargs):
        super().__init__("subtask_controller", **kwargs)
        self.policy_name = declare(
            self, "policy", "expert", "expert: the subtask expert and the termination oracle; learned: a trained "
            "SubtaskController (see checkpoint); hcrl_ros/rounds/policies.py", choices=sorted(SUBTASK_POLICIES))
        checkpoint = declare(self, "checkpoint", "", "policy learned: its SubtaskController checkpoint "
                             "file, e.g. models/subtask_controller.pt")
        self.declare_match_timeouts()
        self.min_subscribers = 1 + declare(self, "observers", 0, "passive subscribers of every round topic "
                                           "(e.g. a recorder)", minimum=0)
        # Exact: the policy is a pure function, and the meta controller keeps the subtask in most rounds.
        compute_ahead = declare(self, "compute_ahead", True, "while the meta controller decides, compute the "
                                "action for the subtask in force (a sampling policy: its forward pass), used if "
                                "it keeps it")
        precision = declare(self, "precision", "auto", "policy learned: float precision of its network (auto: "
                            "bf16 only where the CPU runs it natively, else fp32)", choices=PRECISIONS)
        device = declare(self, "device", "auto", f"policy learned: where its network runs: {DEVICES}",
                         check=_device_name)
        values = {"checkpoint": checkpoint, "precision": precision, "device": device}
        # one policy per world of the observations (Observation.world): the 2D one now, a 3D one when needed
        policies = WorldPolicies(lambda world: make_subtask_policy(self.policy_name, values, world))
        self.core = SubtaskRounds(policies.get, self.reject, self.get_logger(), compute_ahead=compute_ahead)

        self.termination_pub = self.create_publisher(M.Termination, TERMINATION_TOPIC, ROUND_QOS)
        self.action_pub = self.create_publisher(M.Action, ACTION_TOPIC, ROUND_QOS)
        # a batched env's rounds (docs/design.md §2, "Batched rounds"): one answer message per batch
        self.termination_batch_pub = self.create_publisher(M.TerminationBatch, TERMINATION_BATCH_TOPIC, ROUND_QOS)
        self.action_batch_pub = self.create_publisher(M.ActionBatch, ACTION_BATCH_TOPIC, ROUND_QOS)
        self.subscribe_rounds(M.Observation, OBSERVATION_TOPIC, M.ObservationBatch, OBSERVATION_BATCH_TOPIC,
                              OBSERVATION_BATCH, self._observations)
        self.subscribe_rounds(M.SubtaskArguments, SUBTASK_TOPIC, M.SubtaskArgumentsBatch, SUBTASK_BATCH_TOPIC,
                              SUBTASK_BATCH, self._subtasks)
        self.batched = False  # whether the observations followed come on the batch topics
        self._round_msgs: dict[str, object] = {}  # the current round's answers by kind, as sent (re-sent on a copy)
        self.get_logger().info(f"subtask controller ready: policy={self.policy_name}")

    # ------------------------------------------------------------------ inputs
    def _observations(self, elements, topic: str, stamp) -> None:
        reply = self.core.on_observations(C.seen(elements), topic)
        if reply.new_round:
            self.hop[topic].add(self.age(stamp))
            self.batched, self._round_msgs = topic == "observation_batch", {}
        self._publish(reply)

    def _subtasks(self, elements, topic: str, stamp) -> None:
        subtasks = []
        for m in elements:
            try:
                subtasks.append(((m.episode, m.step), C.subtask_from_msg(m, self.core.spec)))
            except C.Rejected as err:
                self.reject(topic, "invalid", f"episode {m.episode} step {m.step}: {err}")
        self.hop[topic].add(self.age(stamp))
        self._publish(self.core.on_subtasks(subtasks, topic), resend=("action",))

    # ------------------------------------------------------------------ answers
    def _publish(self, reply, resend=("termination", "action")) -> None:
        pubs = ((self.action_batch_pub, self.termination_batch_pub) if self.batched
                else (self.action_pub, self.termination_pub))
        if reply.resend:  # the env re-sent the round (all our answers), or the meta controller its subtask
            for kind in resend:
                if kind in self._round_msgs:
                    self._resend(pubs[0] if kind == "action" else pubs[1], self._round_msgs[kind])
        if not (reply.actions or reply.terminations):
            return
        spec, stamp = self.core.spec, self.stamp()
        self.count_round()
        actions = [C.action_msg(*a.key, a.action, a.probability, a.distribution, spec=spec) for a in reply.actions]
        terminations = [C.termination_msg(*t.key, *(t.subtask or (None, None)), t.probability, t.terminated,
                                          spec=spec) for t in reply.terminations]
        if self.batched:
            self._publish_batches(actions, terminations, stamp, reply)
            return
        for msg, kind in [(m, "action") for m in actions] + [(m, "termination") for m in terminations]:
            msg.header.stamp = stamp  # the round waits for the action only: it goes first
            self._round_msgs[kind] = msg
            self.publish_matched(pubs[0] if kind == "action" else pubs[1], msg,
                                 publishers=(self.termination_pub, self.action_pub))

    def _publish_batches(self, actions, terminations, stamp, reply) -> None:
        both = (self.termination_batch_pub, self.action_batch_pub)
        starts = min((t.key[0] for t in reply.terminations if t.key[1] == 0), default=None)
        if actions:
            out = ACTION_BATCH.pack(M.ActionBatch(), actions)
            out.header.stamp = stamp
            # a round's actions may come in several messages (an element rejected, then sent again): a re-send holds all
            every = [C.action_msg(*a.key, a.action, a.probability, a.distribution, spec=self.core.spec)
                     for a in self.core.round_actions]
            self._round_msgs["action"] = (out if len(every) == len(actions)
                                          else ACTION_BATCH.pack(M.ActionBatch(), every))
            self._round_msgs["action"].header.stamp = stamp
            self.publish_matched(self.action_batch_pub, out, publishers=both, starts=starts)
        if terminations:
            out = self._round_msgs["termination"] = TERMINATION_BATCH.pack(M.TerminationBatch(), terminations)
            out.header.stamp = stamp
            self.publish_matched(self.termination_batch_pub, out, publishers=both, starts=starts)

    def status_line(self) -> str:
        last = self.core.last
        sub = C.subtask_text(*last[0], self.core.spec) if last else "none"
        act = self.core.spec.actions[last[1]] if last else "-"
        return (f"{self.core.followed.where()}; episodes {self.core.episodes} rounds {self.rounds}; "
                f"subtask {sub} action {act}; computed ahead {self.core.ahead_hits}/{self.rounds}; "
                f"ignored: {self.reject.summary()}")

    def stats(self) -> dict:
        d = super().stats()
        d["compute"].update({k: v.as_dict() for k, v in self.core.time.items()})
        d.update(rounds=self.rounds, episodes=self.core.episodes, policy=self.policy_name,
                 run_id=self.core.followed.run_id, run_changes=self.core.followed.run_changes,
                 action_ahead={"hits": self.core.ahead_hits, "misses": self.core.ahead_misses})
        return d


def main(args=None) -> int:
    return run_node(SubtaskControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
