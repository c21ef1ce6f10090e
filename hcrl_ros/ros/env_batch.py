"""The env node's batched rounds (its `batch` parameter B > 1, docs/design.md §2 "Batched rounds"): B episodes
of one BatchedWorld stepped together, one ObservationBatch per round, the world stepped once every episode's
action has come (ActionBatch elements, matched to their episode by its number).

Each episode keeps what the single protocol gives it: its own number (the next one when a row's episode ends:
the world has reset that row already), steps, instruction list (one InstructionList on `instructions` as it
starts, from a latched publisher B deep), EpisodeSummary and digest. A row whose episode gets no action within
`action_timeout` is aborted alone (its summary says why) and starts its next episode; the others are stepped.
Once `episodes` episodes have started, a row whose episode ends goes idle; the run is done when all are.
"""
from __future__ import annotations

import time

import numpy as np

import hcrl_msgs.msg as M
from hcrl_ros import protocol as P
from hcrl_ros.batches import ACTION_BATCH, OBSERVATION_BATCH
from hcrl_ros.ros import convert as C
from hcrl_ros.rounds.keys import classify_answer
from hcrl_ros.ros.qos import (
    ACTION_BATCH_TOPIC, OBSERVATION_BATCH_TOPIC, ROUND_QOS, SUBTASK_BATCH_TOPIC, TERMINATION_BATCH_TOPIC,
)
from hcrl_ros.world.objects import GRID_SIZE, NUM_CHANNELS


class Row:
    """The episode a row of the batch runs: its key, list and answer."""
    __slots__ = ("episode", "step", "instructions", "digest", "action", "last_key")

    def __init__(self):
        self.episode = -1          # -1: idle (no episode to run)
        self.step = 0
        self.instructions = []
        self.digest = ""
        self.action: int | None = None  # the action of the current step, once it came
        self.last_key = None       # key of the action applied before (a second copy of it is a duplicate)

    @property
    def key(self):
        return (self.episode, self.step)


class BatchRounds:
    """The lock-step rounds of an EnvNode with batch B > 1 (the node's publishers, world and counters)."""

    def __init__(self, node, batch: int):
        self.node, self.batch = node, batch
        self.obs_pub = node.create_publisher(M.ObservationBatch, OBSERVATION_BATCH_TOPIC, ROUND_QOS)
        self.action_sub = node.create_subscription(M.ActionBatch, ACTION_BATCH_TOPIC, self._on_actions, ROUND_QOS)
        self.obs_topic = self.obs_pub.topic_name
        self.action_topic = self.action_sub.topic_name
        self.subtask_topic = node.resolve_topic_name(SUBTASK_BATCH_TOPIC)
        self.termination_topic = node.resolve_topic_name(TERMINATION_BATCH_TOPIC)
        self.rows = [Row() for _ in range(batch)]
        self.by_episode: dict[int, int] = {}  # episode -> row
        self.started = 0   # episodes started (the `episodes` limit counts these)
        self.steps = 0     # environment steps applied (rows stepped)
        self.msg = M.ObservationBatch()
        # one Observation per row, filled again each round (a message's construction costs more than its filling)
        self._row_msgs = [self._new_observation() for _ in range(batch)]
        self._actions = np.zeros(batch, dtype=np.int64)

    def _new_observation(self) -> M.Observation:
        msg = M.Observation()
        msg.world = self.node.world_name
        return msg

    # ------------------------------------------------------------------ episodes
    def _may_start(self) -> bool:
        n = self.node
        return not n.max_episodes or self.started < n.max_episodes

    def _start_row(self, i: int) -> None:
        """Row i's world episode (just reset) becomes the env's next episode, or the row goes idle."""
        n, w, row = self.node, self.node.world, self.rows[i]
        if not self._may_start():
            row.episode = -1
            return
        row.episode, row.step, row.action = n.episode, 0, None
        n.episode += 1
        self.started += 1
        self.by_episode[row.episode] = i
        row.instructions = w.instruction_list(i)
        row.digest = n.announce_list(row.instructions, row.episode)

    def _info(self, i: int, reward: float = 0.0) -> P.ObservationInfo:
        w, row = self.node.world, self.rows[i]
        current, num = int(w.current_instruction[i]), int(w.num_instructions[i])
        return P.ObservationInfo(
            episode=row.episode, step=row.step, map_size=int(w.map_size[i]), agent_row=int(w.agent[i, 0]),
            agent_col=int(w.agent[i, 1]), reward=reward, episode_return=float(w.episode_return[i]), done=False,
            success=False, instructions_completed=current, num_instructions=num, current_instruction=current,
            current_instruction_text=row.instructions[current].text if current < num else "",
            run_id=self.node.run_id, instructions_digest=row.digest)

    def _end_row(self, i: int, *, steps, episode_return, success, completed, num, aborted=False, reason="",
                 later: list | None = None) -> None:
        """Row i's episode ends: its summary is published (or put in `later`, to publish after the round's batch)."""
        n, row = self.node, self.rows[i]
        summary = C.summary_msg(
            episode=row.episode, steps=steps, episode_return=episode_return, success=success, aborted=aborted,
            abort_reason=reason, instructions_completed=completed, num_instructions=num, split=n.split,
            seed=n.seed, stamp=n.stamp())
        if later is None:
            n.publish(n.summary_pub, summary)
        else:
            later.append(summary)
        n.finished_episodes += 1
        n.aborted_episodes += aborted
        del self.by_episode[row.episode]
        row.episode = -1

    def start(self) -> None:
        """The first round (or the first after every row was aborted): every row starts an episode."""
        n = self.node
        if self.started:  # (the node's world was reset when it was made)
            n.world.reset()
        for i in range(self.batch):
            self._start_row(i)
        n.phase = "running"
        self._publish([])

    def _publish(self, finished: list) -> None:
        n, msg = self.node, self.msg
        stamp = n.stamp()
        msg.header.stamp, msg.header.frame_id = stamp, C.FRAME_ID
        obs = []
        rewards = self._rewards
        for i, row in enumerate(self.rows):
            if row.episode >= 0:
                info = self._info(i, float(rewards[i]) if rewards is not None else 0.0)
                obs.append(C.observation_msg(n.adapter.state(n.world, i), info, stamp=stamp, msg=self._row_msgs[i]))
        OBSERVATION_BATCH.pack(msg, obs + finished, run_id=n.run_id, world=n.world_name, channels=NUM_CHANNELS,
                               height=GRID_SIZE, width=GRID_SIZE)
        self._rewards = None
        n._published_at = time.monotonic()
        n.deadline = n._published_at + n.action_wait()
        n._resend_at = n._published_at + n.resend_period if n.resend_period > 0 else float("inf")
        if not obs:
            n.publish(self.obs_pub, msg)  # the last episodes' terminal observations
            n.phase = "done"
            n.get_logger().info(f"finished {n.finished_episodes} episodes; idle until shut down")
            return
        n.publish(self.obs_pub, msg)

    _rewards = None

    # ------------------------------------------------------------------ rounds
    def _on_actions(self, msg) -> None:
        n = self.node
        if n.phase != "running":
            return
        actions = n.split_batch(ACTION_BATCH, msg, "action")
        if actions is None:
            return
        for a in actions:
            key = (a.episode, a.step)
            i = self.by_episode.get(a.episode)
            row = self.rows[i] if i is not None else None
            current = row.key if row is not None else None
            kind = classify_answer(key, current, row is not None and row.action is not None,
                                   row.last_key if row is not None else None)
            if row is None and kind == "out_of_order" and self.by_episode and a.episode < min(self.by_episode):
                kind = "stale"  # an episode that has ended
            if kind != "ok":
                n.reject("action", kind, f"episode {key[0]} step {key[1]} (batch element; current: {current})")
                continue
            try:
                row.action = C.action_from_msg(a, n.adapter.spec)
            except C.Rejected as err:
                n.reject("action", "invalid", f"episode {key[0]} step {key[1]}: {err}")
                continue
        n.hop["action"].add(n.age(msg.header.stamp))  # once per batch message
        if any(r.action is not None for r in self.rows):  # the controllers are there: action_timeout counts
            n.deadline = min(n.deadline, n._published_at + n.action_timeout)
        if all(r.action is not None for r in self.rows if r.episode >= 0):
            n.compute["round"].add(time.monotonic() - n._published_at)
            self._step()

    def _step(self, aborted=()) -> None:
        """Step the world with the actions that came; rows in `aborted` (their episode aborted already) are
        reset after the step instead."""
        n, w = self.node, self.node.world
        live = [i for i, r in enumerate(self.rows) if r.episode >= 0]
        for i in range(self.batch):
            self._actions[i] = self.rows[i].action or 0
        n.count_round()
        t0 = time.perf_counter()
        _, reward, done, info = w.step(self._actions)
        n.compute["world_step"].add(time.perf_counter() - t0)
        self.steps += len(live)
        finished, summaries = [], []
        stamp = n.stamp()
        for i in live:
            row = self.rows[i]
            row.last_key, row.action, row.step = row.key, None, row.step + 1
            if not done[i]:
                continue
            grid, (agent_row, agent_col) = n.adapter.terminal_state(w, info, i)
            completed, num = int(info.instructions_completed[i]), int(info.num_instructions[i])
            terminal = P.ObservationInfo(
                episode=row.episode, step=int(info.steps[i]), map_size=int(w.map_size[i]), agent_row=agent_row,
                agent_col=agent_col, reward=float(reward[i]), episode_return=float(info.episode_return[i]),
                done=True, success=bool(info.success[i]), instructions_completed=completed, num_instructions=num,
                current_instruction=completed,
                current_instruction_text=row.instructions[completed].text if completed < num else "",
                run_id=n.run_id, instructions_digest=row.digest)
            finished.append(C.observation_msg(grid, terminal, stamp=stamp, msg=self._new_observation()))
            self._end_row(i, steps=terminal.step, episode_return=terminal.episode_return,
                          success=terminal.success, completed=completed, num=num, later=summaries)
            self._start_row(i)  # the world has reset the row: its next episode
        if aborted:
            w.reset_rows(np.asarray(aborted, dtype=np.int64))
            for i in aborted:
                self._start_row(i)
        self._rewards = np.where(done, 0.0, reward)  # a first observation's reward is 0
        self._rewards[list(aborted)] = 0.0
        self._publish(finished)
        for summary in summaries:  # after the batch: no answer waits for them (a publish cost ~15% of the env's time)
            n.publish(n.summary_pub, summary)

    def abort_unanswered(self, reason: str) -> None:
        """action_timeout passed: the rows without an action are aborted (each its own summary) and start their
        next episodes; the others are stepped. Every row unanswered: the env waits for its peers again."""
        n, w = self.node, self.node.world
        late = [i for i, r in enumerate(self.rows) if r.episode >= 0 and r.action is None]
        everyone = len(late) == sum(r.episode >= 0 for r in self.rows)
        for i in late:
            row = self.rows[i]
            n.get_logger().warning(f"episode {row.episode} aborted at step {row.step}: {reason}",
                                   throttle_duration_sec=1.0)
            self._end_row(i, steps=row.step, episode_return=float(w.episode_return[i]), success=False,
                          completed=int(w.current_instruction[i]), num=int(w.num_instructions[i]), aborted=True,
                          reason=reason)
        if everyone:
            if self._may_start():
                n._enter_waiting()
            else:
                n.phase = "done"
            return
        self._step(aborted=late)

    def abort_all(self, reason: str) -> None:
        w = self.node.world
        for i, row in enumerate(self.rows):
            if row.episode >= 0:
                self._end_row(i, steps=row.step, episode_return=float(w.episode_return[i]), success=False,
                              completed=int(w.current_instruction[i]), num=int(w.num_instructions[i]),
                              aborted=True, reason=reason)

    def resend(self) -> None:
        self.node._resend(self.obs_pub, self.msg)

    def unanswered(self) -> bool:
        return any(r.episode >= 0 and r.action is None for r in self.rows)

    def current_text(self) -> str:
        live = [r for r in self.rows if r.episode >= 0]
        return f"{len(live)} episodes in flight" if live else "none in flight"
