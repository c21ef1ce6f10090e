"""The meta controller node: subtask arguments g_t from (s_t, instruction list, termination b_t of g_{t-1}).

    python -m hcrl_ros.ros.meta_controller_node --ros-args -r __ns:=/hcrl -p policy:=scripted -p enemy_aware:=true

Subscribes (relative names, namespace default /hcrl):
  instructions  hcrl_msgs/InstructionList   latched; candidates buffered by (run id, episode, digest) until
                                            the episode's observations name theirs (they may come before or
                                            after it: different topics are not ordered). Anyone can publish
                                            here, so only the list whose run id and digest match the
                                            observations' is used; the others are rejected as mismatched
                                            (docs/design.md §2)
  observation   hcrl_msgs/Observation       s_t
  termination   hcrl_msgs/Termination       b_t, from the subtask controller (may arrive before s_t: buffered)
Publishes:
  subtask       hcrl_msgs/SubtaskArguments  g_t, once it holds s_t, b_t and the episode's instruction list (a
                                            policy that ignores b_t, with decide_early: once it holds s_t and
                                            the list)

A batched env (docs/design.md §2, "Batched rounds"): observation_batch + termination_batch are answered with one
subtask_batch for the episodes that hold what their round needs, the policy run once on them.

The rounds themselves (what is kept, what is ignored, when an episode is answered) are the round core's,
hcrl_ros/rounds/meta.py; this node converts messages to and from it.

Parameters: policy, enemy_aware, checkpoint, precision, device, match_timeout, startup_match_timeout, observers,
max_batch, decide_early, status_period;
`ros2 param describe /hcrl/meta_controller NAME` gives each one's type, range and meaning (declared in
MetaControllerNode.__init__, with its default). All are read-only but `status_period`.
"""
from __future__ import annotations

import hcrl_msgs.msg as M
from hcrl_ros.device import DEVICES, check_device_name as _device_name
from hcrl_ros.precision import PRECISIONS
from hcrl_ros.batches import OBSERVATION_BATCH, SUBTASK_BATCH, TERMINATION_BATCH
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.node_common import RoundNode, run_node
from hcrl_ros.ros.params import declare
from hcrl_ros.ros.qos import (
    INSTRUCTIONS_TOPIC, LATCHED_READER_QOS, OBSERVATION_BATCH_TOPIC, OBSERVATION_TOPIC, ROUND_QOS,
    SUBTASK_BATCH_TOPIC, SUBTASK_TOPIC, TERMINATION_BATCH_TOPIC, TERMINATION_TOPIC,
)
from hcrl_ros.rounds.meta import KEEP_LISTS, MetaRounds
from hcrl_ros.rounds.policies import META_POLICIES, WorldPolicies, make_meta_policy


class MetaControllerNode(RoundNode):
    def __init__(self, **kwargs):
        super().__init__("meta_controller", **kwargs)
        self.policy_name = declare(
            self, "policy", "scripted", "scripted: follows the instruction list (see enemy_aware); learned: a "
            "trained MetaController (see checkpoint); hcrl_ros/rounds/policies.py", choices=sorted(META_POLICIES))
        values = {"enemy_aware": declare(self, "enemy_aware", True, "scripted policy: interrupt for a nearby "
                                         "enemy (3D: green block) as the Near-Optimal expert does (false: "
                                         "Shortest-Path)"),
                  "checkpoint": declare(self, "checkpoint", "", "policy learned: its MetaController "
                                        "checkpoint file, e.g. models/meta_controller_ac.pt"),
                  "precision": declare(self, "precision", "auto", "policy learned: float precision of its "
                                       "network (auto: bf16 only where the CPU runs it natively, else fp32)",
                                       choices=PRECISIONS),
                  "device": declare(self, "device", "auto", f"policy learned: where its network runs: {DEVICES}",
                                    check=_device_name)}
        self.declare_match_timeouts()
        max_batch = declare(self, "max_batch", 1, "the largest env batch served well: instruction lists not yet "
                            f"bound to an episode are kept, {KEEP_LISTS} per episode of a batch this large "
                            "(a batch's lists all come before its first observations)", minimum=1, maximum=4096)
        self.min_subscribers = 1 + declare(self, "observers", 0, "passive subscribers of every round topic "
                                           "(e.g. a recorder)", minimum=0)
        decide_early = declare(self, "decide_early", True, "a policy that ignores the termination decides and "
                               "publishes as soon as the observation arrives, without waiting for the termination")
        # one policy per world of the observations (Observation.world): the 2D one now, a 3D one when needed
        policies = WorldPolicies(lambda world: make_meta_policy(self.policy_name, values, world))
        self.core = MetaRounds(policies.get, self.reject, self.get_logger(), answer_early=decide_early,
                               max_batch=max_batch)

        self.subtask_pub = self.create_publisher(M.SubtaskArguments, SUBTASK_TOPIC, ROUND_QOS)
        self.subtask_batch_pub = self.create_publisher(M.SubtaskArgumentsBatch, SUBTASK_BATCH_TOPIC, ROUND_QOS)
        self.create_subscription(M.InstructionList, INSTRUCTIONS_TOPIC, self._on_instructions, LATCHED_READER_QOS)
        self.subscribe_rounds(M.Observation, OBSERVATION_TOPIC, M.ObservationBatch, OBSERVATION_BATCH_TOPIC,
                              OBSERVATION_BATCH, self._observations)
        self.subscribe_rounds(M.Termination, TERMINATION_TOPIC, M.TerminationBatch, TERMINATION_BATCH_TOPIC,
                              TERMINATION_BATCH, self._terminations)
        self.batched = False   # whether the observations followed come on the batch topics
        self._round_msg = None  # the current round's answers as one message (published again on a re-send)
        self.get_logger().info(f"meta controller ready: policy={self.policy_name} "
                               f"enemy_aware={values['enemy_aware']}")

    # ------------------------------------------------------------------ inputs
    def _on_instructions(self, msg) -> None:
        try:
            lst = C.instruction_list_from_msg(msg)
        except C.Rejected as err:
            self.reject("instructions", "invalid", f"episode {msg.episode}: {err}")
            return
        self._publish(self.core.on_instructions(lst))

    def _observations(self, elements, topic: str, stamp) -> None:
        reply = self.core.on_observations(C.seen(elements), topic)
        if reply.new_round:
            self.hop[topic].add(self.age(stamp))
            self.batched, self._round_msg = topic == "observation_batch", None
        self._publish(reply)

    def _terminations(self, elements, topic: str, stamp) -> None:
        terminations = []
        for t in elements:
            try:
                terminations.append(C.termination_from_msg(t, self.core.spec))
            except C.Rejected as err:
                self.reject(topic, "invalid", f"episode {t.episode} step {t.step}: {err}")
        self.hop[topic].add(self.age(stamp))
        self._publish(self.core.on_terminations(terminations, topic))

    # ------------------------------------------------------------------ answers
    def _publish(self, reply) -> None:
        if reply.resend and self._round_msg is not None:
            self._resend(self.subtask_batch_pub if self.batched else self.subtask_pub, self._round_msg)
        if not reply.answers:
            return
        spec, stamp = self.core.spec, self.stamp()
        self.count_round()
        if not self.batched:
            for a in reply.answers:
                self._round_msg = C.subtask_msg(*a.key, a.decision, stamp=stamp, spec=spec)
                self.publish_matched(self.subtask_pub, self._round_msg)
            return
        out = SUBTASK_BATCH.pack(M.SubtaskArgumentsBatch(), [C.subtask_msg(*a.key, a.decision, spec=spec)
                                                             for a in reply.answers])
        out.header.stamp = stamp
        # a round's answers may come in several messages (an episode's list came late): a re-send holds all
        if len(reply.answers) == len(self.core.round_answers):
            self._round_msg = out
        else:
            self._round_msg = SUBTASK_BATCH.pack(M.SubtaskArgumentsBatch(), [
                C.subtask_msg(*a.key, a.decision, spec=spec) for a in self.core.round_answers])
            self._round_msg.header.stamp = stamp
        starts = min((a.key[0] for a in reply.answers if a.key[1] == 0), default=None)
        self.publish_matched(self.subtask_batch_pub, out, publishers=(self.subtask_batch_pub,), starts=starts)

    def status_line(self) -> str:
        return (f"{self.core.followed.where()}; episodes {self.core.episodes} rounds {self.rounds}; "
                f"{self.core.last_text()}; waiting for {self.core.waiting_for()}; ignored: {self.reject.summary()}")

    def stats(self) -> dict:
        d = super().stats()
        d["compute"]["decide"] = self.core.decide_time.as_dict()
        d.update(rounds=self.rounds, episodes=self.core.episodes, policy=self.policy_name,
                 run_id=self.core.followed.run_id, run_changes=self.core.followed.run_changes,
                 lists_waiting=len(self.core.candidates))
        return d


def main(args=None) -> int:
    return run_node(MetaControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
