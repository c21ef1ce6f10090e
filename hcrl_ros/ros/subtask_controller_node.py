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
subtask_batch with one action_batch, each element as above, the policy run once on the batch (no work ahead).

Parameters: policy, checkpoint, match_timeout, startup_match_timeout, observers, compute_ahead, status_period;
`ros2 param describe /hcrl/subtask_controller NAME` gives each one's type, range and meaning (declared in
SubtaskControllerNode.__init__, with its default). All are read-only but `status_period`.
"""
from __future__ import annotations

import time

import numpy as np

import hcrl_msgs.msg as M
from hcrl_ros.batches import ACTION_BATCH, SUBTASK_BATCH, TERMINATION_BATCH
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.node_common import RoundAnswers, RoundNode, WorldPolicies, run_node
from hcrl_ros.ros.params import declare
from hcrl_ros.rounds.keys import classify_next
from hcrl_ros.agents.precision import PRECISIONS
from hcrl_ros.ros.policies import SUBTASK_POLICIES, make_subtask_policy
from hcrl_ros.ros.qos import (
    ACTION_BATCH_TOPIC, ACTION_TOPIC, OBSERVATION_BATCH_TOPIC, OBSERVATION_TOPIC, ROUND_QOS, SUBTASK_BATCH_TOPIC,
    SUBTASK_TOPIC, TERMINATION_BATCH_TOPIC, TERMINATION_TOPIC,
)

KEEP_EARLY = 4  # subtasks kept that came before their observation (by key)


class SubtaskControllerNode(RoundNode):
    def __init__(self, **kwargs):
        super().__init__("subtask_controller", **kwargs)
        self.policy_name = declare(
            self, "policy", "expert", "expert: the subtask expert and the termination oracle; learned: a trained "
            "SubtaskController (see checkpoint); hcrl_ros/ros/policies.py", choices=sorted(SUBTASK_POLICIES))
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
        values = {"checkpoint": checkpoint, "precision": precision}
        # one policy per world of the observations (Observation.world): the 2D one now, a 3D one when needed
        self.world_policies = WorldPolicies(lambda world: make_subtask_policy(self.policy_name, values, world))
        self.policy = self.world_policies.get("original")

        self.termination_pub = self.create_publisher(M.Termination, TERMINATION_TOPIC, ROUND_QOS)
        self.action_pub = self.create_publisher(M.Action, ACTION_TOPIC, ROUND_QOS)
        self.round_publishers = (self.termination_pub, self.action_pub)
        self.create_subscription(M.Observation, OBSERVATION_TOPIC, self._on_observation, ROUND_QOS)
        self.create_subscription(M.SubtaskArguments, SUBTASK_TOPIC, self._on_subtask, ROUND_QOS)
        # a batched env's rounds (docs/design.md §2, "Batched rounds"): one answer message per batch
        self.termination_batch_pub = self.create_publisher(M.TerminationBatch, TERMINATION_BATCH_TOPIC, ROUND_QOS)
        self.action_batch_pub = self.create_publisher(M.ActionBatch, ACTION_BATCH_TOPIC, ROUND_QOS)
        self.create_subscription(M.ObservationBatch, OBSERVATION_BATCH_TOPIC, self._on_observation_batch, ROUND_QOS)
        self.create_subscription(M.SubtaskArgumentsBatch, SUBTASK_BATCH_TOPIC, self._on_subtask_batch, ROUND_QOS)
        self._term_batch = M.TerminationBatch()
        self._actions = RoundAnswers(ACTION_BATCH, M.ActionBatch)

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
        self.speculate = compute_ahead and bool(getattr(self.policy, "deterministic", False))
        # a sampling policy's pure part (a learned one's forward pass), for the subtask in force
        self.prepare = getattr(self.policy, "prepare", None) if compute_ahead and not self.speculate else None
        self._ahead = None
        self.ahead_hits = self.ahead_misses = 0
        self.early: dict[tuple[int, int], tuple[int, int]] = {}  # key -> subtask that came before its observation
        self.get_logger().info(f"subtask controller ready: policy={self.policy_name}")

    def _resend_action(self, key) -> None:
        if key == self.current and self.answered:
            self._resend(self.action_pub, self._action_msg)

    def _resend_answers(self) -> None:
        if not self.done:
            self._resend(self.termination_pub, self._term_msg)
            if self.answered:
                self._resend(self.action_pub, self._action_msg)

    def on_new_run(self) -> None:
        self.early.clear()  # subtasks of the run followed before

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
        for stale in [k for k in self.early if k < key]:  # kept for a round that never came
            del self.early[stale]
            self.reject("subtask", "stale", f"episode {stale[0]} step {stale[1]} (kept early; now {key})")
        if self.done:
            return
        if self.subtask is None:
            probability, terminated = 0.0, False
        else:
            t0 = time.perf_counter()
            probability, terminated = self.policy.termination(self.prev_obs, grid, prev_action, self.subtask)
            self.compute["termination"].add(time.perf_counter() - t0)
        verb, target = self.subtask if self.subtask is not None else (None, None)
        term_msg = C.termination_msg(key[0], key[1], verb, target, probability, terminated, stamp=self.stamp(),
                                     msg=self._term_msg, spec=self.spec)
        early = self.early.pop(key, None)
        if early is not None:  # the round waits for the action only: it goes first (a publish blocks ~0.2 ms)
            self._act(key, early)
            self.publish_matched(self.termination_pub, term_msg)
            return
        self.publish_matched(self.termination_pub, term_msg)
        if self.speculate and self.subtask is not None:
            # While the meta controller decides: the action for the subtask in force (most rounds keep it).
            t0 = time.perf_counter()
            self._ahead = (key, self.subtask, self.policy.act(self.prev_obs, grid, self.subtask))
            self.compute["action_ahead"].add(time.perf_counter() - t0)
        elif self.prepare is not None and self.subtask is not None:
            t0 = time.perf_counter()
            self.prepare(self.prev_obs, grid, self.subtask)
            self.compute["action_ahead"].add(time.perf_counter() - t0)

    def _on_subtask(self, msg) -> None:
        key = (msg.episode, msg.step)
        if self._is_next_round(key):
            self._keep_early(key, msg)
            return
        subtask = self.accept_answer(
            "subtask", msg, lambda m: C.subtask_from_msg(m, self.spec), answered=self.answered or self.done,
            state=f"{', answered' if self.answered else ''}{', done' if self.done else ''}",
            on_duplicate=self._resend_action)
        if subtask is not None:
            self._act(key, subtask)

    def _is_next_round(self, key) -> bool:
        """Whether `key` is the round after the current one: (e, s + 1), or step 0 of the next episode."""
        return (self.current is not None and classify_next(key, self.current) == "ok"
                and key[0] <= self.current[0] + 1)

    def _keep_early(self, key, msg) -> None:
        """A subtask ahead of its observation (topics are not ordered): kept, at most KEEP_EARLY, for that round."""
        try:
            subtask = C.subtask_from_msg(msg, self.spec)
        except C.Rejected as err:
            self.reject("subtask", "invalid", f"episode {key[0]} step {key[1]}: {err}")
            return
        if key in self.early:
            self.reject("subtask", "duplicate", f"episode {key[0]} step {key[1]} (early)")
        elif len(self.early) >= KEEP_EARLY:
            self.reject("subtask", "out_of_order", f"episode {key[0]} step {key[1]} (too many early)")
        else:
            self.hop["subtask"].add(self.age(msg.header.stamp))
            self.early[key] = subtask

    def _act(self, key, subtask) -> None:
        """Answer the current round's subtask with an action (the one computed ahead if it was for it)."""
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
            key[0], key[1], action, probability, probabilities, stamp=self.stamp(), msg=self._action_msg,
            spec=self.spec))

    # ------------------------------------------------------------------ batched rounds
    def _open_lane(self, lane) -> None:
        lane.term_msg, lane.action_msg = M.Termination(), M.Action()  # filled again each round
        lane.obs = lane.prev_obs = lane.subtask = lane.last_action = None
        lane.answered = False
        self.episodes += 1

    def _resend_batch_answers(self) -> None:
        self._resend(self.termination_batch_pub, self._term_batch)
        if self._actions:
            self._resend(self.action_batch_pub, self._actions.resend)

    def _on_observation_batch(self, msg) -> None:
        accepted = self.accept_observation_batch(msg, on_duplicate=self._resend_batch_answers,
                                                 open_lane=self._open_lane)
        if not accepted:
            return
        lanes = [lane for lane, _, _ in accepted]
        for lane, _, grid in accepted:
            lane.prev_obs = None if lane.new else lane.obs
            prev_action = lane.last_action if (lane.answered and not lane.new) else None
            lane.prev_action = -1 if prev_action is None else prev_action
            lane.obs, lane.answered, lane.last_action = grid, False, None
        obs = np.stack([lane.obs for lane in lanes])
        prev = np.stack([lane.obs if lane.prev_obs is None else lane.prev_obs for lane in lanes])
        in_force = [lane.subtask is not None for lane in lanes]
        verb = np.array([lane.subtask[0] if f else -1 for lane, f in zip(lanes, in_force)], dtype=np.int64)
        target = np.array([lane.subtask[1] if f else -1 for lane, f in zip(lanes, in_force)], dtype=np.int64)
        prev_action = np.array([lane.prev_action for lane in lanes], dtype=np.int64)
        t0 = time.perf_counter()
        probability, terminated = self.policy.termination_batch(prev, obs, prev_action, verb, target)
        self.compute["termination_batch"].add(time.perf_counter() - t0)
        stamp = self.stamp()
        out = self._term_batch = TERMINATION_BATCH.pack(M.TerminationBatch(), [
            C.termination_msg(*lane.current, int(verb[k]) if in_force[k] else None,
                              int(target[k]) if in_force[k] else None, float(probability[k]), bool(terminated[k]),
                              msg=lane.term_msg, spec=self.spec)
            for k, lane in enumerate(lanes)])
        out.header.stamp = stamp
        self._actions.start()
        new = [lane.episode for lane in lanes if lane.current[1] == 0]
        self.publish_matched(self.termination_batch_pub, out, starts=min(new, default=None),
                             publishers=(self.termination_batch_pub, self.action_batch_pub))

    def _on_subtask_batch(self, msg) -> None:
        ready, resend = [], False
        elements = self.split_batch(SUBTASK_BATCH, msg, "subtask_batch")
        if elements is None:
            return
        for m in elements:
            lane = self.lanes.get(m.episode)
            subtask = self.accept_answer(
                "subtask_batch", m, lambda x: C.subtask_from_msg(x, self.spec),
                answered=lane is not None and lane.answered, current=lane.current if lane is not None else None,
                on_duplicate=lambda key: None, hop=False)
            if subtask is None:
                resend |= lane is not None and lane.answered and (m.episode, m.step) == lane.current
                continue
            ready.append((lane, subtask))
        if resend and not ready and self._actions:
            self._resend(self.action_batch_pub, self._actions.resend)
        if not ready:
            return
        self.hop["subtask_batch"].add(self.age(msg.header.stamp))
        lanes = [lane for lane, _ in ready]
        obs = np.stack([lane.obs for lane in lanes])
        prev = np.stack([lane.obs if lane.prev_obs is None else lane.prev_obs for lane in lanes])
        verb = np.array([g[0] for _, g in ready], dtype=np.int64)
        target = np.array([g[1] for _, g in ready], dtype=np.int64)
        t0 = time.perf_counter()
        action, probability, distributions = self.policy.act_batch(prev, obs, verb, target)
        self.compute["action_batch"].add(time.perf_counter() - t0)
        stamp = self.stamp()
        answers = []
        for k, (lane, subtask) in enumerate(ready):
            lane.subtask, lane.answered, lane.last_action = subtask, True, int(action[k])
            answers.append(C.action_msg(*lane.current, int(action[k]), float(probability[k]),
                                        distributions[k] if distributions is not None else (),
                                        msg=lane.action_msg, spec=self.spec))
        # answers to one batch may come in several messages (an element rejected, then sent again): all kept
        out = self._actions.add(answers, stamp)
        self.count_round()
        self.publish(self.action_batch_pub, out)  # (the termination batch waited for the peers of both)

    def status_line(self) -> str:
        sub = C.subtask_text(*self.subtask, self.spec) if self.subtask else "none"
        act = self.spec.actions[self.last_action] if self.last_action is not None else "-"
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
