"""The environment node: one BatchedWorld(num_envs=1) stepped in lock-step rounds.

    ros2 run / python -m hcrl_ros.ros.env_node --ros-args -r __ns:=/hcrl -p split:=test1 -p seed:=3

Publishes (relative names, under the node's namespace, default /hcrl):
  instructions     hcrl_msgs/InstructionList  latched (transient local), once per episode, with the run id
  observation      hcrl_msgs/Observation      after every reset and step (a round starts here), with the run
                                              id and the digest of the episode's list (docs/design.md §2)
  episode_summary  hcrl_msgs/EpisodeSummary   latched (keep last 100), once per finished or aborted episode
                                              (abort_reason "shutdown" for the one in flight at SIGINT / SIGTERM)
  view/image       sensor_msgs/Image          the observation just published, drawn as `hcrl render` draws it
                                              (rgb8, frame_id hcrl_grid, the observation's stamp); see image_rate
  camera/image_raw sensor_msgs/Image          3D world: the first-person image of every observation (rgb8,
                                              64 x 64, frame_id hcrl_camera, the observation's stamp)
Subscribes:
  action           hcrl_msgs/Action           the answer to the current observation, (episode, step) keyed
With batch B > 1 (docs/design.md §2, "Batched rounds"), observation_batch (ObservationBatch) and action_batch
(ActionBatch) replace observation and action: B episodes a round, each with its own list and summary.
Serves the action:
  execute_instructions  hcrl_msgs/ExecuteInstructions  give the agent a task (`hcrl send`, `ros2 action
                   send_goal`): a goal ends the episode in progress (aborted, "preempted by goal") and runs one
                   episode with its list, feedback after every step, the result at its end (reason success,
                   step_limit, canceled or aborted: <why>). One goal at a time: a goal sent while one runs is
                   rejected. A bad list (the `instructions` parameter's check) is accepted and finished at
                   once with reason "invalid: <why>". Between goals the env runs as it does without
                   them (lists drawn from the split, or the `instructions` parameter's)

Parameters: world, batch, split, seed, episodes, instructions, num_instructions, max_steps, action_timeout,
resend_period, observers, summary_subscribers, peer_timeout, trajectory_log, image_rate, status_period;
`ros2 param describe /hcrl/env NAME` gives each one's type, range and meaning (declared in EnvNode.__init__,
with its default). All are read-only but `instructions` (checked when set, a bad list refused with the reason;
a good one applies from the next episode) and `status_period`. `image_rate` is wall-clock Hz, not "every
step": a round takes ~3 ms and a picture 10-40 ms, so drawing every step would set the pace of the lock-step
run; pictures are drawn only while view/image has subscribers, and a rate above the round rate gives every
observation its picture.

`world` chooses the world (original, forgiving, 3d; hcrl_ros/ros/worlds.py adapts each to the same rounds).
The world does everything: after a terminal step it has already reset itself; this node publishes the
terminal observation (done=True), the EpisodeSummary, then the next episode's InstructionList and first
observation. The run id is drawn at start (protocol.new_run_id), so a restarted env is a new run.

A goal's episode runs on a world of its own (seeded seed + episode, as a list set through the parameter);
the split's world is put back after it and goes on with its next episode. The goal stays ACCEPTED while its
episode runs and is executed (EXECUTING, then its final state and result) from the episode's end: an execute
callback that awaited the episode would keep rclpy 7.1.6's EventsExecutor.spin_once from waiting, a busy
loop (docs/design.md §6).
"""
from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy._rclpy_pybind11 import RCLError
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.action.server import ServerGoalHandle

import hcrl_msgs.msg as M
from hcrl_msgs.action import ExecuteInstructions
from sensor_msgs.msg import Image
from hcrl_ros import protocol as P
from hcrl_ros.options import WORLDS
from hcrl_ros.batches import ACTION_BATCH, OBSERVATION_BATCH
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.node_common import RoundNode, run_node
from hcrl_ros.ros.params import declare
from hcrl_ros.ros.qos import (
    ACTION_BATCH_TOPIC, ACTION_FEEDBACK_QOS, ACTION_TOPIC, CAMERA_IMAGE_TOPIC, CAMERA_QOS, EPISODE_SUMMARY_TOPIC,
    EXECUTE_INSTRUCTIONS_ACTION, INSTRUCTIONS_TOPIC, LATCHED_QOS, OBSERVATION_BATCH_TOPIC, OBSERVATION_TOPIC,
    ROUND_QOS, SUBTASK_BATCH_TOPIC, SUBTASK_TOPIC, SUMMARY_QOS, TERMINATION_BATCH_TOPIC, TERMINATION_TOPIC,
    latched_qos,
)
from hcrl_ros.rounds.env import EnvRounds, Summary
from hcrl_ros.ros.view import ViewPublisher
from hcrl_ros.ros.worlds import world_adapter
from hcrl_ros.world.objects import GRID_SIZE, NUM_CHANNELS
from hcrl_ros.world.tasks import MAX_LIST_LENGTH, SPLITS
from hcrl_ros.world.world import WorldConfig

MAX_STEP_LIMIT = 2**16 - 1  # InstructionList.max_steps is a uint16
MAX_BATCH = 1024


def _writable_file(path: str) -> str | None:
    """What is wrong with `path` as a file to append to ('': none), or None."""
    if path and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
        return "its directory does not exist"
    if path and os.path.isdir(path):
        return "it is a directory"
    return None


PREEMPTED = "preempted by goal"  # abort_reason of the episode a goal ends
CANCELED = "canceled"            # abort_reason of a canceled goal's episode, and its result's reason


@dataclass
class AcceptedGoal:
    """An accepted execute_instructions goal, from its acceptance to its episode's end."""
    handle: ServerGoalHandle
    config: WorldConfig  # (World3DConfig in the 3D world)
    episode: int | None = None     # the env episode it runs as, once started
    cancel_requested: bool = False


class EnvNode(RoundNode):
    def __init__(self, **kwargs):
        super().__init__("env", **kwargs)
        instructions = self._declare_parameters()
        self._traj_actions: list[int] = []
        self._traj_rewards: list[float] = []
        try:
            config = self._config(instructions)
        except ValueError as err:
            raise ValueError(f"env: bad parameters: {err}") from None
        world = (self.adapter.new_world(config, self.seed) if self.batch == 1
                 else self.adapter.new_world(config, self.seed, batch=self.batch))
        world.reset()
        self.run_id = P.new_run_id()
        self.core = EnvRounds(world, self.adapter, run_id=self.run_id, first_episode=self.first_episode,
                              max_episodes=self.max_episodes, announce=self.announce_list, ignored=self.reject)
        self._pending_config: WorldConfig | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._make_endpoints()

        self.deadline = 0.0
        self._resend_at = float("inf")
        self.phase = "waiting_peers"  # -> running -> (waiting_peers after an abort) ... -> done
        self._wait_since = time.monotonic()
        self._wait_logged = False
        self._published_at = 0.0
        self._obs_msg = M.ObservationBatch() if self.batch > 1 else M.Observation()
        # a batch's Observation elements, filled again each round (a message's construction costs more than its filling)
        self._row_msgs = [self._new_observation() for _ in range(self.batch)] if self.batch > 1 else []
        self._obs_msg.world = self.world_name
        self.get_logger().info(
            f"env ready: split={self.split} seed={self.seed} episodes={self.max_episodes or 'unlimited'} "
            f"batch={self.batch} "
            f"world={self.world_name} step_limit={self.world.max_steps} "
            f"instructions={'; '.join(map(str, config.instructions)) if config.instructions else '(drawn)'}; "
            f"run_id={self.run_id}; waiting for {self.min_subscribers} observation subscribers, an action and a "
            f"subtask publisher")

    def _declare_parameters(self) -> str:
        """Declare the node's parameters (each with its default, range and meaning); the `instructions` one's
        value."""
        self.world_name = declare(self, "world", "original", "original or forgiving: the 2D grid world (forgiving: "
                                  "missing targets are placed again); 3d: the 3D block world (docs/design.md §8)",
                                  choices=WORLDS)
        self.adapter = world_adapter(self.world_name)
        self.batch = declare(self, "batch", 1, "episodes stepped together: 1, the single protocol; B > 1, one "
                             "ObservationBatch of B episodes per round on the batch topics (docs/design.md §2, "
                             "'Batched rounds'; 2D worlds, no goals, no view)", minimum=1, maximum=MAX_BATCH)
        self.split = declare(self, "split", "train", "task split the episodes are drawn from (Table 8; 3D world: "
                             "train, test1, test2, Table 3)", choices=tuple(SPLITS))
        self.seed = declare(self, "seed", 0, "seed of the world: maps, instruction lists, enemies", minimum=0)
        self.max_episodes = declare(self, "episodes", 0, "stop after this many episodes and idle until shut "
                                    "down (0: run until shut down)", minimum=0)
        self.first_episode = declare(self, "first_episode", 0, "number of this node's first episode (a restarted "
                                     "env continues its predecessor's numbering, so that episodes stay unique in "
                                     "a bag)", minimum=0, maximum=2**32 - 1)
        instructions = declare(
            self, "instructions", "", "an explicit instruction list, e.g. 'Visit cow; Pick up all milk' ('': "
            "drawn from the split). Settable at run time: checked (solvable in the world), refused with the "
            "reason, or applied from the next episode", read_only=False)
        self.num_instructions = declare(self, "num_instructions", 0, "instructions per drawn list (0: the "
                                        "split's maximum, Table 8)", minimum=0, maximum=MAX_LIST_LENGTH)
        self.max_steps = declare(self, "max_steps", 0, "step limit of an episode (0: the split's, Table 8, scaled "
                                 "for longer lists)",
                                 minimum=0, maximum=MAX_STEP_LIMIT)
        self.action_timeout = declare(self, "action_timeout", 3.0, "seconds to wait for an action (the run's first: "
                                      "peer_timeout, if longer); then the episode is aborted and the next one "
                                      "starts", above=0.0)
        # A receiver drops the copy (same episode and step) but answers it again, so a message lost while
        # discovery was still matching the endpoints (or on an overloaded machine) costs this, not the episode.
        self.resend_period = declare(self, "resend_period", 0.5, "publish the current observation again after "
                                     "this many seconds without an action (0: never)", minimum=0.0)
        observers = declare(self, "observers", 0, "passive subscribers of every round topic (a recorder, a "
                            "monitor): an episode's first round waits until observation has 2 + observers "
                            "matched subscriptions", minimum=0)
        self.min_subscribers = 2 + observers
        self.summary_subscribers = declare(
            self, "summary_subscribers", 0, "the first round also waits until episode_summary has this many matched "
            "subscriptions (`hcrl run`: its monitor and the recorder; its history holds only the last 100)",
            minimum=0)
        self.peer_timeout = declare(self, "peer_timeout", 30.0, "log an error when peers are still missing "
                                    "after this many seconds; also the run's first round's action timeout", above=0.0)
        self.trajectory_log = declare(
            self, "trajectory_log", "", "a file to append one JSON line per finished episode to: the actions "
            "the env applied, as they arrived, and the rewards ({episode, actions, rewards, steps, "
            "episode_return, success, aborted}); '': off", check=_writable_file)
        if self.batch > 1 and (self.adapter.camera or self.trajectory_log):
            raise ValueError(f"env: batch {self.batch} > 1 runs the 2D worlds only, without trajectory_log "
                             f"(world={self.world_name!r}, trajectory_log={self.trajectory_log!r})")
        self.image_rate = declare(self, "image_rate", 10.0, "most view/image pictures per second (0: off; no view "
                                  "at batch > 1)", minimum=0.0)
        return instructions

    def _make_endpoints(self) -> None:
        """The publishers and subscriptions of the protocol the `batch` parameter picks, the camera, the view
        and the execute_instructions action server."""
        self.instructions_pub = self.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC,
                                                      LATCHED_QOS if self.batch == 1 else latched_qos(self.batch))
        self.summary_pub = self.create_publisher(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, SUMMARY_QOS)
        if self.batch == 1:
            self.obs_pub = self.create_publisher(M.Observation, OBSERVATION_TOPIC, ROUND_QOS)
            self.action_sub = self.create_subscription(
                M.Action, ACTION_TOPIC, lambda msg: self._on_actions([msg], msg.header.stamp), ROUND_QOS)
        else:  # the batch topics only (the peers' checks below read these)
            self.obs_pub = self.create_publisher(M.ObservationBatch, OBSERVATION_BATCH_TOPIC, ROUND_QOS)
            self.action_sub = self.create_subscription(M.ActionBatch, ACTION_BATCH_TOPIC, self._on_action_batch,
                                                       ROUND_QOS)
        self._action_from_msg = functools.partial(C.action_from_msg, spec=self.adapter.spec)
        self.camera_pub = (self.create_publisher(Image, CAMERA_IMAGE_TOPIC, CAMERA_QOS) if self.adapter.camera
                           else None)
        self._start_action_server()
        self._obs_topic = self.obs_pub.topic_name
        self._action_topic = self.action_sub.topic_name
        self._subtask_topic = self.resolve_topic_name(SUBTASK_TOPIC if self.batch == 1 else SUBTASK_BATCH_TOPIC)
        self._termination_topic = self.resolve_topic_name(TERMINATION_TOPIC if self.batch == 1
                                                          else TERMINATION_BATCH_TOPIC)
        self.view = (ViewPublisher(self, self.image_rate, self.adapter.draw)
                     if self.image_rate > 0 and self.batch == 1 else None)

    # ------------------------------------------------------------------ parameters
    def _config(self, instructions: str, max_steps: int = 0) -> WorldConfig:
        """The checked WorldConfig of an instruction list ('' = drawn from the split) with this node's parameters
        (`max_steps` > 0 overrides the parameter's): ValueError with the reason (unknown verb or object, too
        many instructions, unsolvable). The `instructions` parameter and goals both come through here."""
        config = self.adapter.config(self.split, instructions, self.num_instructions, max_steps or self.max_steps)
        self.adapter.new_world(config, self.seed, pool_size=1).reset()  # one episode: raises for an unsolvable list
        return config

    def _on_set_parameters(self, params) -> SetParametersResult:
        for param in params:
            if param.name != "instructions":
                continue
            if self.batch > 1:
                return SetParametersResult(successful=False, reason="instructions cannot change at batch > 1")
            try:
                config = self._config(param.value)
            except ValueError as err:
                self.get_logger().error(f"refused instructions {param.value!r}: {err}")
                return SetParametersResult(successful=False, reason=str(err))
            self._pending_config = config
            self.get_logger().info(f"instructions set to {param.value!r}; applies from the next episode")
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ peers
    def _peers_matched(self) -> bool:
        return (self.obs_pub.get_subscription_count() >= self.min_subscribers
                and self.action_sub.get_publisher_count() >= 1
                and self.summary_pub.get_subscription_count() >= self.summary_subscribers)

    def _peers_in_graph(self) -> bool:
        """A node that publishes `action` and one that publishes `subtask` both subscribe `observation`, and
        every round topic has its subscribers (its peer + the observers) in this node's view of the graph:
        the controllers' first answers then rarely wait for a subscriber still being discovered."""
        readers = {(i.node_namespace, i.node_name) for i in self.get_subscriptions_info_by_topic(self._obs_topic)}
        for topic in (self._action_topic, self._subtask_topic):
            writers = {(i.node_namespace, i.node_name) for i in self.get_publishers_info_by_topic(topic)}
            if not writers & readers:
                return False
        observers = self.min_subscribers - 2
        return all(self.count_subscribers(topic) >= 1 + observers
                   for topic in (self._action_topic, self._subtask_topic, self._termination_topic))

    # ------------------------------------------------------------------ episodes
    @property
    def world(self):
        return self.core.world

    @world.setter
    def world(self, world) -> None:  # a new list's world, a goal's, and the split's again after it
        self.core.world = world

    @property
    def episode(self) -> int:
        """The single protocol's episode in progress, or the next one."""
        row = self.core.rows[0]
        return row.episode if row.episode >= 0 else self.core.next_episode

    def _start_episode(self) -> None:
        """The first round, or the first after a wait for peers: every row starts an episode (the single
        protocol: on a new list's or a goal's world when one waits)."""
        if self.batch > 1:
            if self.core.started:  # (the world was reset when it was made)
                self.world.reset()
            for i in range(self.batch):
                if self.core.may_start():
                    self.core.start_row(i)
            self.phase = "running"
            self._publish_batch([])
            return
        if self._pending_config is not None:
            self.world = self.adapter.new_world(self._pending_config, self.seed + self.episode)
            self.world.reset()
            self._pending_config = None
        self._begin_goal_episode()
        self._traj_actions, self._traj_rewards = [], []
        self.core.start_row(0)
        self.phase = "running"
        self._publish_observation(self.adapter.state(self.world), self.core.info(0))
        self.get_logger().debug(f"episode {self.episode} started")

    def announce_list(self, instructions, episode: int) -> str:
        """Publish an episode's InstructionList; returns its digest (what its observations carry)."""
        max_steps = self.world.max_steps
        self.publish(self.instructions_pub, C.instruction_list_msg(
            instructions, episode, self.split, max_steps, run_id=self.run_id, stamp=self.stamp()))
        return P.instructions_digest(self.split, [i.kind for i in instructions], [i.obj for i in instructions],
                                     [i.text for i in instructions], max_steps)

    def action_wait(self) -> float:
        """Seconds a round waits for its action. The run's first round also waits for the controllers to
        discover each other (seconds on a loaded machine; the observation is re-sent meanwhile), until a first
        answer shows they have (a batch's first action element)."""
        return self.action_timeout if self.rounds else max(self.action_timeout, self.peer_timeout)

    def _action_wait_name(self) -> str:
        waited = self.deadline - self._published_at
        return f"{'action_timeout' if waited <= self.action_timeout else 'peer_timeout'}={waited:g} s"

    def _round_published(self) -> None:
        self._published_at = time.monotonic()
        self.deadline = self._published_at + self.action_wait()
        self._resend_at = self._published_at + self.resend_period if self.resend_period > 0 else float("inf")

    def _publish_observation(self, state, info: P.ObservationInfo) -> None:
        msg = self.adapter.observation_msg(state, info, self.stamp(), self._obs_msg)
        self._round_published()
        self.publish(self.obs_pub, msg)
        if self.camera_pub is not None:  # the observation's own image, for image tools
            self.publish(self.camera_pub, msg.camera)
        if self.view is not None:  # drawn while the controllers compute their answers
            self.view.offer(msg, self.core.rows[0].instructions, self.world.max_steps)

    def _publish_summary(self, summary: Summary) -> None:
        self.publish(self.summary_pub, C.summary_msg(
            episode=summary.episode, steps=summary.steps, episode_return=summary.episode_return,
            success=summary.success, aborted=summary.aborted, abort_reason=summary.abort_reason,
            instructions_completed=summary.instructions_completed, num_instructions=summary.num_instructions,
            split=self.split, seed=self.seed, stamp=self.stamp()))

    def _end_episode(self, terminal: P.ObservationInfo | None = None, reason: str = "") -> None:
        """The single protocol's episode ends, at its terminal observation or aborted (`reason`); the next one
        starts when the peers are there."""
        summary = self.core.end_row(0, terminal, reason)
        if self.trajectory_log:
            import json

            with open(self.trajectory_log, "a") as f:
                f.write(json.dumps({"episode": summary.episode, "actions": self._traj_actions,
                                    "rewards": self._traj_rewards, "steps": summary.steps,
                                    "episode_return": summary.episode_return, "success": summary.success,
                                    "aborted": summary.aborted}) + "\n")
        self._publish_summary(summary)
        self._end_goal_episode(summary)
        if self.max_episodes and self.core.finished >= self.max_episodes:
            self.phase = "done"
            self.get_logger().info(f"finished {self.core.finished} episodes; idle until shut down (goals are "
                                   "still served)")
        elif not summary.aborted and self._peers_matched():
            self._start_episode()
        else:
            self._enter_waiting()

    def _enter_waiting(self) -> None:
        self.phase = "waiting_peers"
        self._wait_since = time.monotonic()
        self._wait_logged = False

    def abort(self, reason: str) -> None:
        """The single protocol's episode in progress is aborted; its world draws the next one."""
        world, row = self.world, self.core.rows[0]
        self.get_logger().warning(f"episode {row.episode} aborted at step {row.step}: {reason}")
        self._end_episode(reason=reason)
        if self.phase != "done":
            world.reset()  # (a goal's world, when the goal's episode was aborted: the split's goes on)

    # ------------------------------------------------------------------ rounds
    def _on_action_batch(self, msg) -> None:
        actions = self.split_batch(ACTION_BATCH, msg, "action")
        if actions is not None:
            self._on_actions(actions, msg.header.stamp)

    def _on_actions(self, actions, stamp) -> None:
        """Action messages (the single protocol's, one) or an ActionBatch's elements: the world is stepped
        once every episode in flight has its action."""
        self.core.take_actions(actions, "action", self._action_from_msg)
        self.hop["action"].add(self.age(stamp))
        if self.phase != "running":
            return
        if self.batch > 1 and self.core.any_answered():  # the controllers are there: action_timeout counts
            self.deadline = min(self.deadline, self._published_at + self.action_timeout)
        if self.core.answered():
            self.compute["round"].add(time.monotonic() - self._published_at)
            self._step_batch() if self.batch > 1 else self._step()

    def _step(self) -> None:
        """The single protocol's step: the next observation, or the terminal one and the episode's end."""
        action = self.core.rows[0].action
        self.count_round()
        t0 = time.perf_counter()
        _, reward, done, info = self.core.step()
        self.compute["world_step"].add(time.perf_counter() - t0)
        if self.trajectory_log:
            self._traj_actions.append(action)
            self._traj_rewards.append(float(reward[0]))
        if done[0]:
            state, terminal = self.core.terminal(0, reward, info)
            self._publish_observation(state, terminal)
            self._publish_goal_feedback(terminal)
            self._end_episode(terminal)
        else:
            observed = self.core.info(0, float(reward[0]))
            self._publish_observation(self.adapter.state(self.world), observed)
            self._publish_goal_feedback(observed)

    # ------------------------------------------------------------------ batched rounds
    def _new_observation(self) -> M.Observation:
        msg = M.Observation()
        msg.world = self.world_name
        return msg

    def _publish_batch(self, finished: list, rewards=None) -> None:
        """One ObservationBatch: every episode in flight, and the terminal observations of those that just ended
        (`finished`). With none in flight, the run is done."""
        msg, stamp = self._obs_msg, self.stamp()
        msg.header.stamp, msg.header.frame_id = stamp, C.FRAME_ID
        live = self.core.live()
        obs = [C.observation_msg(self.adapter.state(self.world, i),
                                 self.core.info(i, float(rewards[i]) if rewards is not None else 0.0),
                                 stamp=stamp, msg=self._row_msgs[i]) for i in live]
        OBSERVATION_BATCH.pack(msg, obs + finished, run_id=self.run_id, world=self.world_name, channels=NUM_CHANNELS,
                               height=GRID_SIZE, width=GRID_SIZE)
        self._round_published()
        self.publish(self.obs_pub, msg)
        if not live:  # the last episodes' terminal observations
            self.phase = "done"
            self.get_logger().info(f"finished {self.core.finished} episodes; idle until shut down")

    def _step_batch(self, aborted=()) -> None:
        """Step the world with the actions that came; rows in `aborted` (their episode aborted already) are
        reset after the step instead. A row whose episode ends starts the next one (the world has reset it)."""
        core, w = self.core, self.world
        self.count_round()
        t0 = time.perf_counter()
        live, reward, done, info = core.step()
        self.compute["world_step"].add(time.perf_counter() - t0)
        finished, summaries, stamp = [], [], self.stamp()
        for i in live:
            if not done[i]:
                continue
            state, terminal = core.terminal(i, reward, info)
            finished.append(C.observation_msg(state, terminal, stamp=stamp, msg=self._new_observation()))
            summaries.append(core.end_row(i, terminal))
            if core.may_start():
                core.start_row(i)
        if aborted:
            w.reset_rows(np.asarray(aborted, dtype=np.int64))
            for i in aborted:
                if core.may_start():
                    core.start_row(i)
        rewards = np.where(done, 0.0, reward)  # a first observation's reward is 0
        rewards[list(aborted)] = 0.0
        self._publish_batch(finished, rewards)
        for summary in summaries:  # after the batch: no answer waits for them (a publish cost ~15% of the env's time)
            self._publish_summary(summary)

    def _abort_late(self, reason: str) -> None:
        """action_timeout passed: the episodes without an action are aborted (each its own summary) and their
        rows start their next episodes; the others are stepped. Every one unanswered: the env waits for its
        peers again."""
        late = self.core.unanswered()
        everyone = len(late) == len(self.core.live())
        for i in late:
            row = self.core.rows[i]
            self.get_logger().warning(f"episode {row.episode} aborted at step {row.step}: {reason}",
                                      throttle_duration_sec=1.0)
            self._publish_summary(self.core.end_row(i, reason=reason))
        if not everyone:
            self._step_batch(aborted=late)
        elif self.core.may_start():
            self._enter_waiting()
        else:
            self.phase = "done"

    # ------------------------------------------------------------------ goals (execute_instructions action)
    def _start_action_server(self) -> None:
        self._goal: AcceptedGoal | None = None  # the accepted goal whose episode waits to start or runs
        self._goal_results: dict[bytes, ExecuteInstructions.Result] = {}  # finished goals, until reported
        self._world_between_goals = None  # the split's world, while a goal's episode runs
        self.action_server = ActionServer(
            self, ExecuteInstructions, EXECUTE_INSTRUCTIONS_ACTION, self._report_goal,
            goal_callback=self._on_goal_request, handle_accepted_callback=self._on_goal_accepted,
            cancel_callback=self._on_cancel_request, feedback_pub_qos_profile=ACTION_FEEDBACK_QOS)

    def _on_goal_request(self, request) -> GoalResponse:
        if self._goal is not None:
            self.get_logger().warning(f"goal {request.instructions!r} rejected: another goal runs (one at a time)")
            return GoalResponse.REJECT
        if self.batch > 1:
            self.get_logger().warning(f"goal {request.instructions!r} rejected: goals run at batch 1 only")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _on_goal_accepted(self, handle: ServerGoalHandle) -> None:
        text = handle.request.instructions
        try:
            if not text.strip():  # '' means "drawn from the split" for the parameter only
                raise ValueError("empty instruction list")
            config = self._config(text, handle.request.max_steps)
        except ValueError as err:
            self._finish_goal(handle, ExecuteInstructions.Result(reason=f"invalid: {err}"))
            return
        self._goal = AcceptedGoal(handle, config)
        if self.phase == "running":
            self.abort(PREEMPTED)
        if self.phase == "done":
            self._enter_waiting()  # goals are served after the `episodes` limit too
        self.get_logger().info(f"goal {text!r} accepted; it runs as episode {self.episode}")

    def _on_cancel_request(self, handle: ServerGoalHandle) -> CancelResponse:
        if self._goal is None or self._goal.handle != handle:
            return CancelResponse.REJECT  # finished already
        self._goal.cancel_requested = True  # served by tick(), once rclpy has moved the goal to CANCELING
        return CancelResponse.ACCEPT

    def _serve_cancel_request(self) -> None:
        goal = self._goal
        if goal is None or not goal.cancel_requested:
            return
        if goal.episode is None:  # still waiting for its episode to start: nothing ran
            self._goal = None
            self._finish_goal(goal.handle, ExecuteInstructions.Result(
                reason=CANCELED, num_instructions=len(goal.config.instructions)))
            if self.max_episodes and self.core.finished >= self.max_episodes:
                self.phase = "done"  # it left the idle state for this goal only
        else:
            self.abort(CANCELED)

    def _begin_goal_episode(self) -> None:
        """Called as an episode starts: a goal waiting for it gets it, on a world of its own."""
        goal = self._goal
        if goal is None or goal.episode is not None:
            return
        goal.episode = self.episode
        self._world_between_goals = self.world
        self.world = self.adapter.new_world(goal.config, self.seed + self.episode, pool_size=1)
        self.world.reset()

    def _publish_goal_feedback(self, info: P.ObservationInfo) -> None:
        goal = self._goal
        if goal is None or goal.episode != info.episode:
            return
        try:
            goal.handle.publish_feedback(ExecuteInstructions.Feedback(
                episode=info.episode, step=info.step, current_instruction=info.current_instruction,
                current_instruction_text=info.current_instruction_text,
                instructions_completed=info.instructions_completed, episode_return=info.episode_return))
        except RCLError as err:
            self.publish_failures += 1
            self.get_logger().error(f"failed to publish goal feedback: {err}")

    def _end_goal_episode(self, summary: Summary) -> None:
        """Called as an episode ends (its summary published): the goal it ran finishes, with its result."""
        goal = self._goal
        if goal is None or goal.episode != summary.episode:
            return
        self._goal = None
        self.world, self._world_between_goals = self._world_between_goals, None
        if summary.aborted:
            outcome = CANCELED if summary.abort_reason == CANCELED else f"aborted: {summary.abort_reason}"
        else:
            outcome = "success" if summary.success else "step_limit"
        self._finish_goal(goal.handle, ExecuteInstructions.Result(
            success=summary.success, episode_return=summary.episode_return, steps=summary.steps,
            instructions_completed=summary.instructions_completed, num_instructions=summary.num_instructions,
            episode=summary.episode, reason=outcome))

    def _finish_goal(self, handle: ServerGoalHandle, result) -> None:
        self.get_logger().info(f"goal {handle.request.instructions!r} finished: {result.reason}")
        self._goal_results[bytes(handle.goal_id.uuid)] = result
        handle.execute()  # the executor then runs _report_goal, which sends the result

    def _report_goal(self, handle: ServerGoalHandle):
        """The action's execute callback: a finished goal's final state and result."""
        result = self._goal_results.pop(bytes(handle.goal_id.uuid))
        if result.reason == CANCELED:
            handle.canceled()
        elif result.success:
            handle.succeed()
        else:
            handle.abort()
        return result

    # ------------------------------------------------------------------ main-loop hooks
    def on_stop(self) -> None:
        # An episode cut by SIGINT / SIGTERM is closed like any other (readers of a bag count it as aborted),
        # and its summary and last observation must reach the recorder before this process is gone.
        if self.phase == "running":
            if self.batch > 1:
                for i in self.core.live():
                    self._publish_summary(self.core.end_row(i, reason="shutdown"))
                self.phase = "done"
            else:
                self.abort("shutdown")
            self.wait_for_acknowledgements()

    def tick(self) -> None:
        self._serve_cancel_request()
        if self.phase == "running":
            self._watch_round()
        elif self.phase == "waiting_peers":
            self._watch_peers()
        super().tick()

    def _watch_round(self) -> None:
        """An unanswered round: re-sent after resend_period, its late episodes aborted after the deadline."""
        late, now = self.core.unanswered(), time.monotonic()
        if not late:
            return
        row = self.core.rows[late[0]]
        what = f"episode {row.episode} step {row.step}" if self.batch == 1 else "batch"
        if now > self.deadline:
            if self.batch > 1:
                self._abort_late(f"no action within {self._action_wait_name()}")
            else:
                self.abort(f"no action for {what} within {self._action_wait_name()}")
        elif now > self._resend_at:
            self._resend_at = now + self.resend_period
            if self.resent == 0:
                self.get_logger().warning(
                    f"no action for {what} after {self.resend_period:g} s: "
                    f"{'observation' if self.batch == 1 else 'observations'} re-sent (logged once; counted in "
                    "the stats)")
            self._resend(self.obs_pub, self._obs_msg)

    def _watch_peers(self) -> None:
        if self._peers_matched() and self._peers_in_graph() and (
                self.view is None or self.view.matched(self.min_subscribers - 2)):
            if self._wait_logged:
                self.get_logger().info("peers matched; starting")
            self._start_episode()
        elif not self._wait_logged and time.monotonic() - self._wait_since > self.peer_timeout:
            self._wait_logged = True
            self.get_logger().error(
                f"still waiting for peers after {self.peer_timeout:g} s: observation has "
                f"{self.obs_pub.get_subscription_count()}/{self.min_subscribers} subscribers, action "
                f"{self.action_sub.get_publisher_count()} publishers, episode_summary "
                f"{self.summary_pub.get_subscription_count()}/{self.summary_subscribers} subscribers; is a "
                "controller missing?")

    def status_line(self) -> str:
        core = self.core
        if self.batch > 1:
            live = len(core.live())
            at = f"batch {self.batch}: {f'{live} episodes in flight' if live else 'none in flight'}"
        else:
            row = core.rows[0]
            at = f"episode {self.episode} step {row.step if row.episode >= 0 else '-'}"
        return (f"{at} ({self.phase}); episodes done {core.finished} (aborted {core.aborted}); rounds "
                f"{self.rounds}{f', steps {core.steps}' if self.batch > 1 else ''}; round mean "
                f"{self.compute['round'].as_dict()['mean_us']} us; ignored: {self.reject.summary()}")

    def stats(self) -> dict:
        d = super().stats()
        d.update(episodes=self.core.finished, aborted=self.core.aborted, rounds=self.rounds, run_id=self.run_id)
        if self.batch > 1:
            d.update(batch=self.batch, steps=self.core.steps)
        return d

    def destroy_node(self) -> None:
        if self.view is not None:
            self.view.close()
        super().destroy_node()


def main(args=None) -> int:
    return run_node(EnvNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
