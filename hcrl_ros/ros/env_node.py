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
With batch B > 1 (hcrl_ros/ros/env_batch.py), observation_batch (ObservationBatch) and action_batch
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
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.node_common import RoundNode, run_node
from hcrl_ros.ros.params import declare
from hcrl_ros.ros.qos import (
    ACTION_FEEDBACK_QOS, ACTION_TOPIC, CAMERA_IMAGE_TOPIC, CAMERA_QOS, EPISODE_SUMMARY_TOPIC,
    EXECUTE_INSTRUCTIONS_ACTION, INSTRUCTIONS_TOPIC, LATCHED_QOS, OBSERVATION_TOPIC, ROUND_QOS, SUBTASK_TOPIC,
    SUBTASK_BATCH_TOPIC, SUMMARY_QOS, TERMINATION_BATCH_TOPIC, TERMINATION_TOPIC, latched_qos,
)
from hcrl_ros.ros.env_batch import BatchRounds
from hcrl_ros.ros.view import ViewPublisher
from hcrl_ros.ros.worlds import world_adapter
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
        self._traj_actions: list[int] = []
        self._traj_rewards: list[float] = []
        try:
            config = self._config(instructions)
        except ValueError as err:
            raise ValueError(f"env: bad parameters: {err}") from None
        self.world = (self.adapter.new_world(config, self.seed) if self.batch == 1
                      else self.adapter.new_world(config, self.seed, batch=self.batch))
        self.world.reset()
        self._pending_config: WorldConfig | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.instructions_pub = self.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC,
                                                      LATCHED_QOS if self.batch == 1 else latched_qos(self.batch))
        self.summary_pub = self.create_publisher(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, SUMMARY_QOS)
        self.batch_rounds = BatchRounds(self, self.batch) if self.batch > 1 else None
        if self.batch_rounds is None:
            self.obs_pub = self.create_publisher(M.Observation, OBSERVATION_TOPIC, ROUND_QOS)
            self.action_sub = self.create_subscription(M.Action, ACTION_TOPIC, self._on_action, ROUND_QOS)
        else:  # the batch topics only (the peers' checks below read these)
            self.obs_pub, self.action_sub = self.batch_rounds.obs_pub, self.batch_rounds.action_sub
        self._action_from_msg = functools.partial(C.action_from_msg, spec=self.adapter.spec)
        self.camera_pub = (self.create_publisher(Image, CAMERA_IMAGE_TOPIC, CAMERA_QOS) if self.adapter.camera
                           else None)
        self._start_action_server()
        self._obs_topic = self.obs_pub.topic_name
        self._action_topic = self.action_sub.topic_name
        self._subtask_topic = self.resolve_topic_name(SUBTASK_TOPIC if self.batch == 1 else SUBTASK_BATCH_TOPIC)
        self._termination_topic = self.resolve_topic_name(TERMINATION_TOPIC if self.batch == 1
                                                          else TERMINATION_BATCH_TOPIC)
        image_rate = declare(self, "image_rate", 10.0, "most view/image pictures per second (0: off; no view "
                             "at batch > 1)", minimum=0.0)
        self.view = (ViewPublisher(self, image_rate, self.adapter.draw) if image_rate > 0 and self.batch == 1
                     else None)

        self.episode = self.first_episode  # episode number (counts resets of this node's world)
        self.current: tuple[int, int] | None = None  # (episode, step) of the observation awaiting an action
        self.answered = False
        self.last_key: tuple[int, int] | None = None  # key of the last action applied
        self.deadline = 0.0
        self._resend_at = float("inf")
        self.phase = "waiting_peers"  # -> running -> (waiting_peers after an abort) ... -> done
        self._wait_since = time.monotonic()
        self._wait_logged = False
        self.finished_episodes = 0
        self.aborted_episodes = 0
        self._published_at = 0.0
        self._obs_msg = M.Observation()
        self._obs_msg.world = self.world_name
        self._episode_instructions = []
        self._episode_digest = ""
        self._map_size = 0
        self.run_id = P.new_run_id()
        self.get_logger().info(
            f"env ready: split={self.split} seed={self.seed} episodes={self.max_episodes or 'unlimited'} "
            f"batch={self.batch} "
            f"world={self.world_name} step_limit={self.world.max_steps} "
            f"instructions={'; '.join(map(str, config.instructions)) if config.instructions else '(drawn)'}; "
            f"run_id={self.run_id}; waiting for {self.min_subscribers} observation subscribers, an action and a "
            f"subtask publisher")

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
    def _episode_info(self) -> P.ObservationInfo:
        w = self.world
        current, n = int(w.current_instruction[0]), int(w.num_instructions[0])
        instr = self._episode_instructions
        return P.ObservationInfo(
            episode=self.episode, step=int(w.steps[0]), map_size=self._map_size, agent_row=int(w.agent[0, 0]),
            agent_col=int(w.agent[0, 1]), reward=0.0, episode_return=float(w.episode_return[0]), done=False,
            success=False, instructions_completed=current, num_instructions=n, current_instruction=current,
            current_instruction_text=instr[current].text if current < n else "", run_id=self.run_id,
            instructions_digest=self._episode_digest)

    def _start_episode(self) -> None:
        if self.batch_rounds is not None:
            self.batch_rounds.start()
            return
        if self._pending_config is not None:
            self.world = self.adapter.new_world(self._pending_config, self.seed + self.episode)
            self.world.reset()
            self._pending_config = None
        self._begin_goal_episode()
        w = self.world
        self._traj_actions, self._traj_rewards = [], []
        self._episode_instructions = w.instruction_list(0)
        self._episode_digest = self.announce_list(self._episode_instructions, self.episode)
        self._map_size = self.adapter.map_size(w)
        self.phase = "running"
        self._publish_observation(self.adapter.state(w), self._episode_info())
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

    def _publish_observation(self, state, info: P.ObservationInfo) -> None:
        msg = self.adapter.observation_msg(state, info, self.stamp(), self._obs_msg)
        self.current = (info.episode, info.step)
        self.answered = info.done
        self._published_at = time.monotonic()
        self.deadline = self._published_at + self.action_wait()
        self._resend_at = self._published_at + self.resend_period if self.resend_period > 0 else float("inf")
        self.publish(self.obs_pub, msg)
        if self.camera_pub is not None:  # the observation's own image, for image tools
            self.publish(self.camera_pub, msg.camera)
        if self.view is not None:  # drawn while the controllers compute their answers
            self.view.offer(msg, self._episode_instructions, self.world.max_steps)

    def _end_episode(self, *, steps, episode_return, success, completed, num, aborted=False, reason="") -> None:
        if self.trajectory_log:
            import json

            with open(self.trajectory_log, "a") as f:
                f.write(json.dumps({"episode": self.episode, "actions": self._traj_actions,
                                    "rewards": self._traj_rewards, "steps": steps,
                                    "episode_return": episode_return, "success": success,
                                    "aborted": aborted}) + "\n")
        self.publish(self.summary_pub, C.summary_msg(
            episode=self.episode, steps=steps, episode_return=episode_return, success=success, aborted=aborted,
            abort_reason=reason, instructions_completed=completed, num_instructions=num, split=self.split,
            seed=self.seed, stamp=self.stamp()))
        self._end_goal_episode(steps=steps, episode_return=episode_return, success=success, completed=completed,
                               num=num, aborted=aborted, reason=reason)
        self.finished_episodes += 1
        self.aborted_episodes += aborted
        self.episode += 1
        self.current, self.answered = None, False
        if self.max_episodes and self.finished_episodes >= self.max_episodes:
            self.phase = "done"
            self.get_logger().info(f"finished {self.finished_episodes} episodes; idle until shut down (goals are "
                                   "still served)")
        elif not aborted and self._peers_matched():
            self._start_episode()
        else:
            self._enter_waiting()

    def _enter_waiting(self) -> None:
        self.phase = "waiting_peers"
        self._wait_since = time.monotonic()
        self._wait_logged = False

    def abort(self, reason: str) -> None:
        w = self.world
        self.get_logger().warning(f"episode {self.episode} aborted at step {int(w.steps[0])}: {reason}")
        self._end_episode(steps=int(w.steps[0]), episode_return=float(w.episode_return[0]), success=False,
                          completed=int(w.current_instruction[0]), num=int(w.num_instructions[0]),
                          aborted=True, reason=reason)
        if self.phase != "done":
            w.reset()  # the next episode (the world draws it)

    # ------------------------------------------------------------------ rounds
    def _on_action(self, msg) -> None:
        action = self.accept_answer("action", msg, self._action_from_msg, answered=self.answered,
                                    last_key=self.last_key)
        if action is None:
            return
        self.compute["round"].add(time.monotonic() - self._published_at)
        self.answered, self.last_key = True, (msg.episode, msg.step)
        self.count_round()
        t0 = time.perf_counter()
        _, reward, done, info = self.world.step(np.array([action]))
        self.compute["world_step"].add(time.perf_counter() - t0)
        if self.trajectory_log:
            self._traj_actions.append(action)
            self._traj_rewards.append(float(reward[0]))
        if done[0]:
            state, (agent_row, agent_col) = self.adapter.terminal_state(self.world, info)
            completed, num = int(info.instructions_completed[0]), int(info.num_instructions[0])
            instr = self._episode_instructions
            terminal = P.ObservationInfo(
                episode=self.episode, step=int(info.steps[0]), map_size=self._map_size,
                agent_row=agent_row, agent_col=agent_col, reward=float(reward[0]),
                episode_return=float(info.episode_return[0]), done=True, success=bool(info.success[0]),
                instructions_completed=completed, num_instructions=num, current_instruction=completed,
                current_instruction_text=instr[completed].text if completed < num else "", run_id=self.run_id,
                instructions_digest=self._episode_digest)
            self._publish_observation(state, terminal)
            self._publish_goal_feedback(terminal)
            self._end_episode(steps=terminal.step, episode_return=terminal.episode_return,
                              success=terminal.success, completed=completed, num=num)
        else:
            info1 = self._episode_info()
            info1.reward = float(reward[0])
            self._publish_observation(self.adapter.state(self.world), info1)
            self._publish_goal_feedback(info1)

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
            if self.max_episodes and self.finished_episodes >= self.max_episodes:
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

    def _end_goal_episode(self, *, steps, episode_return, success, completed, num, aborted, reason) -> None:
        """Called as an episode ends (its summary published): the goal it ran finishes, with its result."""
        goal = self._goal
        if goal is None or goal.episode != self.episode:
            return
        self._goal = None
        self.world, self._world_between_goals = self._world_between_goals, None
        if aborted:
            outcome = CANCELED if reason == CANCELED else f"aborted: {reason}"
        else:
            outcome = "success" if success else "step_limit"
        self._finish_goal(goal.handle, ExecuteInstructions.Result(
            success=success, episode_return=episode_return, steps=steps, instructions_completed=completed,
            num_instructions=num, episode=self.episode, reason=outcome))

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
            if self.batch_rounds is not None:
                self.batch_rounds.abort_all("shutdown")
                self.phase = "done"
            else:
                self.abort("shutdown")
            self.wait_for_acknowledgements()

    def tick(self) -> None:
        self._serve_cancel_request()
        if self.phase == "running" and self.batch_rounds is not None:
            rounds, now = self.batch_rounds, time.monotonic()
            if rounds.unanswered() and now > self.deadline:
                rounds.abort_unanswered(f"no action within {self._action_wait_name()}")
            elif rounds.unanswered() and now > self._resend_at:
                self._resend_at = now + self.resend_period
                if self.resent == 0:
                    self.get_logger().warning(f"batch not answered after {self.resend_period:g} s: observations "
                                              "re-sent (logged once; counted in the stats)")
                rounds.resend()
        elif self.phase == "running":
            now = time.monotonic()
            if not self.answered and now > self.deadline:
                self.abort(f"no action for episode {self.current[0]} step {self.current[1]} "
                           f"within {self._action_wait_name()}")
            elif not self.answered and now > self._resend_at:
                self._resend_at = now + self.resend_period
                if self.resent == 0:
                    self.get_logger().warning(
                        f"no action for episode {self.current[0]} step {self.current[1]} after "
                        f"{self.resend_period:g} s: observation re-sent (logged once; counted in the stats)")
                self._resend(self.obs_pub, self._obs_msg)
        elif self.phase == "waiting_peers":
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
        super().tick()

    def status_line(self) -> str:
        if self.batch_rounds is not None:
            return (f"batch {self.batch}: {self.batch_rounds.current_text()} ({self.phase}); episodes done "
                    f"{self.finished_episodes} (aborted {self.aborted_episodes}); rounds {self.rounds}, steps "
                    f"{self.batch_rounds.steps}; round mean {self.compute['round'].as_dict()['mean_us']} us; "
                    f"ignored: {self.reject.summary()}")
        return (f"episode {self.episode} step {self.current[1] if self.current else '-'} ({self.phase}); "
                f"episodes done {self.finished_episodes} (aborted {self.aborted_episodes}); rounds {self.rounds}; "
                f"round mean {self.compute['round'].as_dict()['mean_us']} us; ignored: {self.reject.summary()}")

    def stats(self) -> dict:
        d = super().stats()
        d.update(episodes=self.finished_episodes, aborted=self.aborted_episodes, rounds=self.rounds)
        if self.batch_rounds is not None:
            d.update(batch=self.batch, steps=self.batch_rounds.steps)
        return d

    def destroy_node(self) -> None:
        if self.view is not None:
            self.view.close()
        super().destroy_node()


def main(args=None) -> int:
    return run_node(EnvNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
