"""The environment node: one BatchedWorld(num_envs=1) stepped in lock-step rounds.

    ros2 run / python -m hcrl_ros.ros.env_node --ros-args -r __ns:=/hcrl -p split:=test1 -p seed:=3

Publishes (relative names, under the node's namespace, default /hcrl):
  instructions     hcrl_msgs/InstructionList  latched (transient local), once per episode
  observation      hcrl_msgs/Observation      after every reset and step (a round starts here)
  episode_summary  hcrl_msgs/EpisodeSummary   latched (keep last 100), once per finished or aborted episode
  view/image       sensor_msgs/Image          the observation just published, drawn as `hcrl render` draws it
                                              (rgb8, frame_id hcrl_grid, the observation's stamp); see image_rate
Subscribes:
  action           hcrl_msgs/Action           the answer to the current observation, (episode, step) keyed

Parameters (read-only unless noted):
  split (train)              task split: train, validation, test1..test4
  seed (0)                   seed of the world (map, instruction lists, enemy)
  episodes (0)               stop after this many episodes (0: run for ever); then the node idles
  forgiving (false)          forgiving world (missing targets are placed again)
  instructions ('')          an explicit list, e.g. "Visit cow; Pick up all milk" ('' = drawn from the
                             split). Settable at run time: the value is parsed and checked (solvable in
                             the world) in an on-set-parameters callback, a bad one is refused with the
                             reason and the node keeps serving; a good one applies from the next episode
  num_instructions (0)       list length (0: the split's maximum, Table 8)
  max_steps (0)              step limit (0: the split's, Table 8)
  action_timeout (3.0)       seconds to wait for an action; then the episode is aborted and the next starts
  resend_period (0.5)        publish the current observation again after this many seconds without an
                             action (0: never). Receivers drop the copy (same episode and step) but answer
                             it again, so a message lost while discovery was still matching the endpoints
                             (or on an overloaded machine) costs half a second, not the episode
  observers (0)              passive subscribers of every round topic (a recorder, a monitor): the first
                             round of an episode waits until `observation` has 2 + observers matched
                             subscriptions (the two controllers and these)
  peer_timeout (0.0)         log an error when peers are still missing after this many seconds (0: 30 s)
  trajectory_log ('')        a file to append one JSON line per finished episode to: the actions the env
                             applied, as they arrived, and the rewards ({"episode", "actions", "rewards",
                             "steps", "episode_return", "success", "aborted"}); '' = off
  image_rate (10.0)          most view/image pictures per second (0: no such topic; hcrl_ros/ros/view.py).
                             Wall-clock Hz, not "every step": a round takes ~3 ms and a picture 10-40 ms, so
                             drawing every step would set the pace of the lock-step run. Drawn only while the
                             topic has subscribers; a rate above the round rate gives every observation its
                             picture
  status_period (5.0)        seconds between status lines

The world does everything: after a terminal step it has already reset itself; this node publishes the
terminal observation (done=True), the EpisodeSummary, then the next episode's InstructionList and first
observation.
"""
from __future__ import annotations

import time

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

import hcrl_msgs.msg as M
from hcrl_ros import protocol as P
from hcrl_ros.ros import convert as C
from hcrl_ros.ros.node_common import RoundNode, run_node
from hcrl_ros.ros.params import declare
from hcrl_ros.ros.qos import (
    ACTION_TOPIC, EPISODE_SUMMARY_TOPIC, INSTRUCTIONS_TOPIC, LATCHED_QOS, OBSERVATION_TOPIC, ROUND_QOS,
    SUBTASK_TOPIC, SUMMARY_QOS, TERMINATION_TOPIC,
)
from hcrl_ros.ros.view import ViewPublisher
from hcrl_ros.world.objects import AGENT_CHANNEL, GRID_SIZE
from hcrl_ros.world.tasks import get_split, parse_instruction_list
from hcrl_ros.world.world import BatchedWorld, WorldConfig


def world_config(split: str, instructions: str = "", num_instructions: int = 0, max_steps: int = 0,
                 forgiving: bool = False) -> WorldConfig:
    """The WorldConfig of the env node's parameters; ValueError with the reason when they don't make one."""
    get_split(split)
    fixed = tuple(parse_instruction_list(instructions)) if instructions.strip() else None
    return WorldConfig(split=split, instructions=fixed,
                       num_instructions=(int(num_instructions),) if num_instructions and fixed is None else None,
                       max_steps=int(max_steps) or None, forgiving=bool(forgiving))


def check_config(config: WorldConfig, seed: int) -> None:
    """Generate one episode of `config` (raises ValueError for, e.g., an unsolvable instruction list)."""
    BatchedWorld(1, config, seed, pool_size=1).reset()


class EnvNode(RoundNode):
    def __init__(self, **kwargs):
        super().__init__("env", **kwargs)
        ro = ParameterDescriptor(read_only=True)
        p = {name: self.declare_parameter(name, default, ro).value for name, default in (
            ("split", "train"), ("seed", 0), ("episodes", 0), ("forgiving", False), ("num_instructions", 0),
            ("max_steps", 0), ("action_timeout", 3.0), ("resend_period", 0.5), ("observers", 0),
            ("peer_timeout", 0.0), ("trajectory_log", ""))}
        instructions = self.declare_parameter(
            "instructions", "", ParameterDescriptor(description="e.g. 'Visit cow; Pick up all milk'")).value
        self.split, self.seed = str(p["split"]), int(p["seed"])
        self.max_episodes, self.forgiving = int(p["episodes"]), bool(p["forgiving"])
        self.num_instructions, self.max_steps = int(p["num_instructions"]), int(p["max_steps"])
        self.action_timeout = float(p["action_timeout"])
        self.resend_period = float(p["resend_period"])
        self.min_subscribers = 2 + int(p["observers"])
        self.peer_timeout = float(p["peer_timeout"]) or 30.0
        self.trajectory_log = str(p["trajectory_log"])
        self._traj_actions: list[int] = []
        self._traj_rewards: list[float] = []
        if self.seed < 0:
            raise ValueError(f"parameter seed must be >= 0, got {self.seed}")
        if self.action_timeout <= 0:
            raise ValueError(f"parameter action_timeout must be > 0, got {self.action_timeout}")
        try:
            config = self._config(instructions)
            check_config(config, self.seed)
        except ValueError as err:
            raise ValueError(f"env: bad parameters: {err}") from None
        self.world = BatchedWorld(1, config, self.seed)
        self.world.reset()
        self._pending_config: WorldConfig | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.obs_pub = self.create_publisher(M.Observation, OBSERVATION_TOPIC, ROUND_QOS)
        self.instructions_pub = self.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC, LATCHED_QOS)
        self.summary_pub = self.create_publisher(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, SUMMARY_QOS)
        self.action_sub = self.create_subscription(M.Action, ACTION_TOPIC, self._on_action, ROUND_QOS)
        self._obs_topic = self.obs_pub.topic_name
        self._action_topic = self.action_sub.topic_name
        self._subtask_topic = self.resolve_topic_name(SUBTASK_TOPIC)
        self._termination_topic = self.resolve_topic_name(TERMINATION_TOPIC)
        image_rate = declare(self, "image_rate", 10.0, "most view/image pictures per second (0: off)", minimum=0.0)
        self.view = ViewPublisher(self, image_rate) if image_rate > 0 else None

        self.episode = 0            # episode number (counts resets of this node's world, from 0)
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
        self._episode_instructions = []
        self._map_size = 0
        self.get_logger().info(
            f"env ready: split={self.split} seed={self.seed} episodes={self.max_episodes or 'unlimited'} "
            f"forgiving={self.forgiving} step_limit={self.world.max_steps} "
            f"instructions={'; '.join(map(str, config.instructions)) if config.instructions else '(drawn)'}; "
            f"waiting for {self.min_subscribers} observation subscribers, an action and a subtask publisher")

    # ------------------------------------------------------------------ parameters
    def _config(self, instructions: str) -> WorldConfig:
        return world_config(self.split, instructions, self.num_instructions, self.max_steps, self.forgiving)

    def _on_set_parameters(self, params) -> SetParametersResult:
        for param in params:
            if param.name != "instructions":
                continue
            if not isinstance(param.value, str):
                return SetParametersResult(successful=False, reason="instructions must be a string, e.g. "
                                                                    "'Visit cow; Pick up all milk'")
            try:
                config = self._config(param.value)
                check_config(config, self.seed)
            except ValueError as err:
                self.get_logger().error(f"refused instructions {param.value!r}: {err}")
                return SetParametersResult(successful=False, reason=str(err))
            self._pending_config = config
            self.get_logger().info(f"instructions set to {param.value!r}; applies from the next episode")
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ peers
    def _peers_matched(self) -> bool:
        return (self.obs_pub.get_subscription_count() >= self.min_subscribers
                and self.action_sub.get_publisher_count() >= 1)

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
            current_instruction_text=instr[current].text if current < n else "")

    def _start_episode(self) -> None:
        if self._pending_config is not None:
            self.world = BatchedWorld(1, self._pending_config, self.seed + self.episode)
            self.world.reset()
            self._pending_config = None
        w = self.world
        self._traj_actions, self._traj_rewards = [], []
        self._episode_instructions = w.instruction_list(0)
        self._map_size = int(w.map_size[0])
        self.publish(self.instructions_pub, C.instruction_list_msg(
            self._episode_instructions, self.episode, self.split, w.max_steps, stamp=self.stamp()))
        self.phase = "running"
        self._publish_observation(w.obs[0], self._episode_info())
        self.get_logger().debug(f"episode {self.episode} started")

    def _publish_observation(self, grid, info: P.ObservationInfo) -> None:
        msg = C.observation_msg(grid, info, stamp=self.stamp(), msg=self._obs_msg)
        self.current = (info.episode, info.step)
        self.answered = info.done
        self._published_at = time.monotonic()
        self.deadline = self._published_at + self.action_timeout
        self._resend_at = self._published_at + self.resend_period if self.resend_period > 0 else float("inf")
        self.publish(self.obs_pub, msg)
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
        self.finished_episodes += 1
        self.aborted_episodes += aborted
        self.episode += 1
        self.current, self.answered = None, False
        if self.max_episodes and self.finished_episodes >= self.max_episodes:
            self.phase = "done"
            self.get_logger().info(f"finished {self.finished_episodes} episodes; idle until shut down")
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
                          completed=int(w.current_instruction[0]), num=int(w.num_instructions[0]), aborted=True, reason=reason)
        if self.phase != "done":
            w.reset()  # the next episode (the world draws it)

    # ------------------------------------------------------------------ rounds
    def _on_action(self, msg) -> None:
        action = self.accept_answer("action", msg, C.action_from_msg, answered=self.answered, last_key=self.last_key)
        if action is None:
            return
        self.compute["round"].add(time.monotonic() - self._published_at)
        self.answered, self.last_key = True, (msg.episode, msg.step)
        self.count_round()
        t0 = time.perf_counter()
        obs, reward, done, info = self.world.step(np.array([action]))
        self.compute["world_step"].add(time.perf_counter() - t0)
        if self.trajectory_log:
            self._traj_actions.append(action)
            self._traj_rewards.append(float(reward[0]))
        if done[0]:
            grid = info.terminal_observation[0]
            agent = int(np.argmax(grid[AGENT_CHANNEL]))
            completed, num = int(info.instructions_completed[0]), int(info.num_instructions[0])
            instr = self._episode_instructions
            terminal = P.ObservationInfo(
                episode=self.episode, step=int(info.steps[0]), map_size=self._map_size,
                agent_row=agent // GRID_SIZE, agent_col=agent % GRID_SIZE, reward=float(reward[0]),
                episode_return=float(info.episode_return[0]), done=True, success=bool(info.success[0]),
                instructions_completed=completed, num_instructions=num, current_instruction=completed,
                current_instruction_text=instr[completed].text if completed < num else "")
            self._publish_observation(grid, terminal)
            self._end_episode(steps=terminal.step, episode_return=terminal.episode_return,
                              success=terminal.success, completed=completed, num=num)
        else:
            info1 = self._episode_info()
            info1.reward = float(reward[0])
            self._publish_observation(obs[0], info1)

    # ------------------------------------------------------------------ main-loop hooks
    def tick(self) -> None:
        if self.phase == "running":
            now = time.monotonic()
            if not self.answered and now > self.deadline:
                self.abort(f"no action for episode {self.current[0]} step {self.current[1]} "
                           f"within action_timeout={self.action_timeout:g} s")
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
                    f"{self.action_sub.get_publisher_count()} publishers; is a controller missing?")
        super().tick()

    def status_line(self) -> str:
        return (f"episode {self.episode} step {self.current[1] if self.current else '-'} ({self.phase}); "
                f"episodes done {self.finished_episodes} (aborted {self.aborted_episodes}); rounds {self.rounds}; "
                f"round mean {self.compute['round'].as_dict()['mean_us']} us; ignored: {self.reject.summary()}")

    def stats(self) -> dict:
        d = super().stats()
        d.update(episodes=self.finished_episodes, aborted=self.aborted_episodes, rounds=self.rounds)
        return d

    def destroy_node(self) -> None:
        if self.view is not None:
            self.view.close()
        super().destroy_node()


def main(args=None) -> int:
    return run_node(EnvNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
