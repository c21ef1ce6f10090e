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
subtask_batch for the episodes that hold their observation, termination and list, the policy run once on them
(it always waits for the termination there).

Parameters: policy, enemy_aware, checkpoint, match_timeout, startup_match_timeout, observers, max_batch, decide_early,
status_period;
`ros2 param describe /hcrl/meta_controller NAME` gives each one's type, range and meaning (declared in
MetaControllerNode.__init__, with its default). All are read-only but `status_period`.
"""
from __future__ import annotations

import itertools
import time

import numpy as np

import hcrl_msgs.msg as M
from hcrl_ros import protocol as P
from hcrl_ros.batches import SUBTASK_BATCH, TERMINATION_BATCH
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.node_common import RoundAnswers, RoundNode, WorldPolicies, run_node
from hcrl_ros.ros.params import declare
from hcrl_ros.rounds.keys import classify_next
from hcrl_ros.agents.precision import PRECISIONS
from hcrl_ros.ros.policies import META_POLICIES, make_meta_policy
from hcrl_ros.ros.qos import (
    INSTRUCTIONS_TOPIC, LATCHED_READER_QOS, OBSERVATION_BATCH_TOPIC, OBSERVATION_TOPIC, ROUND_QOS,
    SUBTASK_BATCH_TOPIC, SUBTASK_TOPIC, TERMINATION_BATCH_TOPIC, TERMINATION_TOPIC,
)
from hcrl_ros.world.objects import VERBS

KEEP_LISTS = 8     # candidate instruction lists kept, not yet bound to an episode
KEEP_PENDING = 4   # early terminations kept (by key)


def list_key(lst: P.InstructionList) -> tuple[str, int, str]:
    """What tells instruction lists apart: (run id, episode, digest)."""
    return lst.run_id, lst.episode, lst.digest


class ListCandidates:
    """Instruction lists heard on `instructions` and not yet bound to an episode, by (run id, episode,
    digest). The bound is kept against a flood of spoofed lists: what goes first is a list of another run
    than the observations' (kept at all only for an env that restarts: its first list may come before its
    first observation), then the list for the furthest episode, then the oldest; the env's real list for the
    next episode, published just before that episode's first observation, is the last to go."""

    def __init__(self, limit: int = KEEP_LISTS):
        self.limit = limit
        self.lists: dict[tuple[str, int, str], tuple[int, P.InstructionList]] = {}  # key -> (arrival, list)
        self._arrival = itertools.count()

    def __len__(self):
        return len(self.lists)

    def __contains__(self, key) -> bool:
        return key in self.lists

    def add(self, lst: P.InstructionList, run_id: str | None, episode: int | None) -> P.InstructionList | None:
        """Keep `lst` (the observations followed are of `run_id`, in `episode`); the list given up for the
        bound, if one is (it may be `lst` itself)."""
        self.lists[list_key(lst)] = (next(self._arrival), lst)
        if len(self.lists) <= self.limit:
            return None

        def worth(item):  # higher: keep
            (run, e, _), (arrival, _) = item
            ours = run == run_id
            return ours, -(e - episode) if ours and episode is not None else 0, arrival

        key, (_, dropped) = min(self.lists.items(), key=worth)
        del self.lists[key]
        return dropped

    def bind(self, run_id: str, episode: int, digest: str):
        """At an observation of (run_id, episode) naming `digest`: the episode's list (or None, not heard
        yet), and [(list, kind, reason)] of the lists that this observation rules out: the same run's lists
        for earlier episodes (stale), and every other list for this episode or an earlier one (mismatched)."""
        found, ruled_out = None, []
        for key, (_, lst) in list(self.lists.items()):
            run, e, d = key
            if key == (run_id, episode, digest):
                found = lst
            elif e > episode:
                continue
            elif run == run_id and e < episode:
                ruled_out.append((lst, "stale", f"episode {e} (current episode {episode})"))
            elif run != run_id:
                ruled_out.append((lst, "mismatched", f"episode {e}: run id {run}, the observations' is {run_id}"))
            else:
                ruled_out.append((lst, "mismatched", f"episode {e}: digest {d}, the observations' is {digest}"))
            del self.lists[key]
        return found, ruled_out


class MetaControllerNode(RoundNode):
    def __init__(self, **kwargs):
        super().__init__("meta_controller", **kwargs)
        self.policy_name = declare(
            self, "policy", "scripted", "scripted: follows the instruction list (see enemy_aware); learned: a "
            "trained MetaController (see checkpoint); hcrl_ros/ros/policies.py", choices=sorted(META_POLICIES))
        values = {"enemy_aware": declare(self, "enemy_aware", True, "scripted policy: interrupt for a nearby "
                                         "enemy (3D: green block) as the Near-Optimal expert does (false: "
                                         "Shortest-Path)"),
                  "checkpoint": declare(self, "checkpoint", "", "policy learned: its MetaController "
                                        "checkpoint file, e.g. models/meta_controller_ac.pt"),
                  "precision": declare(self, "precision", "auto", "policy learned: float precision of its "
                                       "network (auto: bf16 only where the CPU runs it natively, else fp32)",
                                       choices=PRECISIONS)}
        self.declare_match_timeouts()
        max_batch = declare(self, "max_batch", 1, "the largest env batch served well: instruction lists not yet "
                            f"bound to an episode are kept, {KEEP_LISTS} per episode of a batch this large "
                            "(a batch's lists all come before its first observations)", minimum=1, maximum=4096)
        self.min_subscribers = 1 + declare(self, "observers", 0, "passive subscribers of every round topic "
                                           "(e.g. a recorder)", minimum=0)
        decide_early = declare(self, "decide_early", True, "a policy that ignores the termination decides and "
                               "publishes as soon as the observation arrives, without waiting for the termination")
        # one policy per world of the observations (Observation.world): the 2D one now, a 3D one when needed
        self.world_policies = WorldPolicies(lambda world: make_meta_policy(self.policy_name, values, world))
        self.policy = self.world_policies.get("original")

        self.subtask_pub = self.create_publisher(M.SubtaskArguments, SUBTASK_TOPIC, ROUND_QOS)
        self.round_publishers = (self.subtask_pub,)
        self.create_subscription(M.InstructionList, INSTRUCTIONS_TOPIC, self._on_instructions, LATCHED_READER_QOS)
        self.create_subscription(M.Observation, OBSERVATION_TOPIC, self._on_observation, ROUND_QOS)
        self.create_subscription(M.Termination, TERMINATION_TOPIC, self._on_termination, ROUND_QOS)
        # a batched env's rounds (docs/design.md §2, "Batched rounds"): one answer message per batch
        self.subtask_batch_pub = self.create_publisher(M.SubtaskArgumentsBatch, SUBTASK_BATCH_TOPIC, ROUND_QOS)
        self.create_subscription(M.ObservationBatch, OBSERVATION_BATCH_TOPIC, self._on_observation_batch, ROUND_QOS)
        self.create_subscription(M.TerminationBatch, TERMINATION_BATCH_TOPIC, self._on_termination_batch, ROUND_QOS)
        self.batch_pending: dict[tuple[int, int], P.TerminationInfo] = {}  # batch terminations before their round
        self._answers = RoundAnswers(SUBTASK_BATCH, M.SubtaskArgumentsBatch)

        self.candidates = ListCandidates(KEEP_LISTS * max_batch)
        self.list: P.InstructionList | None = None  # the current episode's, bound by the observations
        self.pending: dict[tuple[int, int], P.TerminationInfo] = {}
        self.current: tuple[int, int] | None = None
        self.obs = self.info = self.termination = None
        self.done = self.answered = False
        self.policy_list: tuple[str, int, str] | None = None  # (run id, episode, digest) the policy was reset for
        self.last: P.SubtaskDecision | None = None
        self.episodes = 0
        self._msg = M.SubtaskArguments()
        # answer without the termination (only for a policy that ignores it): a hop off the round's critical path
        self.early = decide_early and not getattr(self.policy, "uses_termination", True)
        self.get_logger().info(f"meta controller ready: policy={self.policy_name} "
                               f"enemy_aware={values['enemy_aware']}")

    # ------------------------------------------------------------------ inputs
    def _on_instructions(self, msg) -> None:
        try:
            lst = C.instruction_list_from_msg(msg)
        except C.Rejected as err:
            self.reject("instructions", "invalid", f"episode {msg.episode}: {err}")
            return
        key = list_key(lst)
        if key in self.candidates or (self.list is not None and key == list_key(self.list)):
            self.reject("instructions", "duplicate", f"episode {lst.episode} (run {lst.run_id}, digest {lst.digest})")
            return
        episode = self.current[0] if self.current is not None else None
        # not decidable yet: before any observation, for a later episode, or another run's (an env restarting)
        if lst.run_id != self.run_id or episode is None or lst.episode > episode:
            dropped = self.candidates.add(lst, self.run_id, episode)
            if dropped is not None:
                self.reject("instructions", "out_of_order",
                            f"episode {dropped.episode} (run {dropped.run_id}): more than {self.candidates.limit} "
                            f"lists waiting for their episode")
            lane = self.lanes.get(lst.episode) if lst.run_id == self.run_id else None
            if lane is not None and lane.list is None and dropped is not lst:  # a batch episode waited for it
                self._bind_lanes([lane])
                self._try_answer_batch()
        elif lst.episode < episode:
            self.reject("instructions", "stale", f"episode {lst.episode} (current episode {episode})")
        elif self.list is None and lst.digest == self.info.instructions_digest:
            self.list = lst
            self._try_answer()
        else:
            self.reject("instructions", "mismatched", f"episode {lst.episode}: digest {lst.digest}, the "
                                                      f"observations' is {self.info.instructions_digest}")

    def on_new_run(self) -> None:
        self.pending.clear()  # terminations of the run followed before

    def _resend_answer(self) -> None:
        if self.answered:
            self._resend(self.subtask_pub, self._msg)

    def _on_observation(self, msg) -> None:
        grid = self.accept_observation(msg, on_duplicate=self._resend_answer)
        if grid is None:
            return
        key = (msg.episode, msg.step)
        if self.current is None or key[0] != self.current[0]:
            self.episodes += 1
        self.current, self.obs, self.info = key, grid, C.observation_info(msg)
        if self.list is None or list_key(self.list) != (self.run_id, key[0], self.info.instructions_digest):
            self.list, ruled_out = self.candidates.bind(self.run_id, key[0], self.info.instructions_digest)
            for lst, kind, reason in ruled_out:
                self.reject("instructions", kind, reason)
        self.done, self.answered = self.info.done, False
        self.termination = self.pending.pop(key, None)
        for early in [k for k in self.pending if k < key]:  # kept for a round that never came
            del self.pending[early]
            self.reject("termination", "stale", f"episode {early[0]} step {early[1]} (kept early; now {key})")
        self._try_answer()

    def _on_termination(self, msg) -> None:
        key = (msg.episode, msg.step)
        try:
            term = C.termination_from_msg(msg, self.spec)
        except C.Rejected as err:
            self.reject("termination", "invalid", f"episode {key[0]} step {key[1]}: {err}")
            return
        if key == self.current:
            # (answered without it is fine: an early answer does not wait for the termination)
            if self.termination is not None or self.done or (self.answered and not self.early):
                self.reject("termination", "duplicate", f"episode {key[0]} step {key[1]}")
                if self.answered:
                    self._resend(self.subtask_pub, self._msg)
                return
            self.hop["termination"].add(self.age(msg.header.stamp))
            self.termination = term
            self._try_answer()
            return
        kind = classify_next(key, self.current)
        if kind == "ok" and self.current is not None and key[0] > self.current[0] + 1:
            kind = "out_of_order"  # an early termination answers the next observation: (e, s + 1) or (e + 1, 0)
        if kind == "ok":  # ahead of its observation (topics are not ordered): keep it for that round
            if key in self.pending:
                self.reject("termination", "duplicate", f"episode {key[0]} step {key[1]} (early)")
            elif len(self.pending) >= KEEP_PENDING:
                self.reject("termination", "out_of_order", f"episode {key[0]} step {key[1]} (too many early)")
            else:
                self.hop["termination"].add(self.age(msg.header.stamp))
                self.pending[key] = term
            return
        self.reject("termination", kind, f"episode {key[0]} step {key[1]} (current: {self.current})")

    # ------------------------------------------------------------------ decision
    def _try_answer(self) -> None:
        if self.current is None or self.done or self.answered:
            return
        if self.termination is None and not self.early:
            return
        episode, step = self.current
        lst = self.list
        if lst is None:
            return  # the episode's InstructionList has not arrived yet: answer when it does
        if self.policy_list != list_key(lst):
            self.policy.reset(lst)
            self.policy_list = list_key(lst)
        t0 = time.perf_counter()
        d = self.policy.decide(self.obs, self.info, lst, self.termination)
        self.compute["decide"].add(time.perf_counter() - t0)
        if not (0 <= d.verb < len(VERBS) and 0 <= d.target < len(self.spec.targets)):
            self.get_logger().error(f"policy {self.policy_name} gave subtask ({d.verb}, {d.target}) out of range")
            return
        self.answered, self.last = True, d
        self.count_round()
        self.publish_matched(self.subtask_pub, C.subtask_msg(episode, step, d, stamp=self.stamp(), msg=self._msg,
                                                             spec=self.spec))

    # ------------------------------------------------------------------ batched rounds
    def _open_lane(self, lane) -> None:
        lane.msg = M.SubtaskArguments()  # filled again each round
        lane.list = lane.obs = lane.info = lane.termination = None
        lane.answered = False
        self.episodes += 1

    def _bind_lanes(self, lanes) -> None:
        """Give episodes of the batch their lists from the candidates (in episode order: binding one rules out
        the candidates of earlier episodes, which are all bound by then)."""
        for lane in sorted(lanes, key=lambda lane: lane.episode):
            if lane.list is None and (self.run_id, lane.episode, lane.digest) in self.candidates:
                lane.list, ruled_out = self.candidates.bind(self.run_id, lane.episode, lane.digest)
                for lst, kind, reason in ruled_out:
                    self.reject("instructions", kind, reason)

    def _resend_batch_answer(self) -> None:
        if self._answers:
            self._resend(self.subtask_batch_pub, self._answers.resend)

    def _on_observation_batch(self, msg) -> None:
        accepted = self.accept_observation_batch(msg, on_duplicate=self._resend_batch_answer,
                                                 open_lane=self._open_lane)
        if not accepted:
            return
        for lane, o, grid in accepted:
            lane.obs, lane.info, lane.answered = grid, C.observation_info(o), False
            lane.termination = self.batch_pending.pop(lane.current, None)
        for lane, o, grid in accepted:  # the terminations kept for rounds that never came
            for key in [k for k in self.batch_pending if k[0] == lane.episode and k < lane.current]:
                del self.batch_pending[key]
                self.reject("termination_batch", "stale", f"episode {key[0]} step {key[1]} (kept early)")
        for key in [k for k in self.batch_pending if k[0] < self.lanes.max_episode and self.lanes.get(k[0]) is None]:
            del self.batch_pending[key]
            self.reject("termination_batch", "stale", f"episode {key[0]} step {key[1]} (kept early; episode over)")
        self._bind_lanes([lane for lane, _, _ in accepted])
        self._answers.start()
        self._try_answer_batch()

    def _on_termination_batch(self, msg) -> None:
        topic = "termination_batch"
        elements = self.split_batch(TERMINATION_BATCH, msg, topic)
        if elements is None:
            return
        for t in elements:
            key = (t.episode, t.step)
            try:
                term = C.termination_from_msg(t, self.spec)
            except C.Rejected as err:
                self.reject(topic, "invalid", f"episode {key[0]} step {key[1]}: {err}")
                continue
            lane = self.lanes.get(t.episode)
            if lane is not None and key == lane.current:
                if lane.termination is not None or lane.answered:
                    self.reject(topic, "duplicate", f"episode {key[0]} step {key[1]}")
                    continue
                lane.termination = term
                continue
            # ahead of its observation batch (topics are not ordered): the next round of a known episode, or
            # step 0 of a later one; kept for it (at most KEEP_PENDING per episode in flight)
            ahead = (classify_next(key, lane.current) == "ok" and key[0] == lane.current[0] if lane is not None
                     else t.step == 0 and t.episode > self.lanes.max_episode)
            if not ahead:
                if lane is not None:  # an earlier step (stale) or one further ahead (out_of_order)
                    kind = classify_next(key, lane.current)
                else:  # an episode that has ended, or a later one's step > 0
                    kind = "stale" if t.episode <= self.lanes.max_episode else "out_of_order"
                self.reject(topic, kind, f"episode {key[0]} step {key[1]} "
                                         f"(current: {lane.current if lane is not None else None})")
            elif key in self.batch_pending:
                self.reject(topic, "duplicate", f"episode {key[0]} step {key[1]} (early)")
            elif len(self.batch_pending) >= KEEP_PENDING * max(1, len(self.lanes)):
                self.reject(topic, "out_of_order", f"episode {key[0]} step {key[1]} (too many early)")
            else:
                self.batch_pending[key] = term
        self.hop[topic].add(self.age(msg.header.stamp))  # once per batch message
        self._try_answer_batch()

    def _try_answer_batch(self) -> None:
        """Answer, in one message, every episode of the batch that holds its observation, termination and list
        and has no answer yet (all of them at once, unless some element was late or rejected)."""
        ready = [lane for lane in self.lanes.by_episode.values()
                 if lane.obs is not None and not lane.answered and lane.termination is not None
                 and lane.list is not None]
        if not ready:
            return
        policy = self.policy
        t0 = time.perf_counter()
        decisions = policy.decide_batch([lane.slot for lane in ready], np.stack([lane.obs for lane in ready]),
                                        [lane.info for lane in ready], [lane.list for lane in ready],
                                        [lane.termination for lane in ready], [lane.new for lane in ready])
        self.compute["decide_batch"].add(time.perf_counter() - t0)
        stamp = self.stamp()
        answers = []
        for lane, d in zip(ready, decisions):
            if not (0 <= d.verb < len(VERBS) and 0 <= d.target < len(self.spec.targets)):
                self.get_logger().error(f"policy {self.policy_name} gave subtask ({d.verb}, {d.target}) out of range")
                continue
            lane.answered, lane.new, self.last = True, False, d
            answers.append(C.subtask_msg(*lane.current, d, msg=lane.msg, spec=self.spec))
        out = self._answers.add(answers, stamp)
        self.count_round()
        new = [lane.episode for lane in ready if lane.current[1] == 0]
        self.publish_matched(self.subtask_batch_pub, out, publishers=(self.subtask_batch_pub,),
                             starts=min(new, default=None))

    def status_line(self) -> str:
        waiting = "-"
        if self.current is not None and not (self.done or self.answered):
            waiting = ("instructions" if self.list is None
                       else "termination" if self.termination is None else "-")
        sub = C.subtask_text(self.last.verb, self.last.target, self.spec) if self.last else "none"
        return (f"episode {self.current[0] if self.current else '-'} step {self.current[1] if self.current else '-'}; "
                f"episodes {self.episodes} rounds {self.rounds}; subtask {sub} "
                f"(instruction {self.last.pointer if self.last else '-'}); waiting for {waiting}; "
                f"ignored: {self.reject.summary()}")

    def stats(self) -> dict:
        d = super().stats()
        d.update(rounds=self.rounds, episodes=self.episodes, policy=self.policy_name,
                 lists_waiting=len(self.candidates))
        return d


def main(args=None) -> int:
    return run_node(MetaControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
