"""The env node's execute_instructions action and `hcrl send`, through a real system: env, meta controller
(scripted) and subtask controller (expert) nodes as processes, a client in this process and `hcrl send`
processes, over real DDS on the session's private domain (conftest.py)."""
from __future__ import annotations

from functools import partial

import os
import re
import signal

import hcrl_msgs.msg as M
from hcrl_msgs.action import ExecuteInstructions
from hcrl_ros.ros.qos import spin_until as qos_spin_until
from hcrl_ros.ros.send import send_goal_with_feedback
from hcrl_ros.ros.qos import (
    ACTION_FEEDBACK_QOS, EPISODE_SUMMARY_TOPIC, EXECUTE_INSTRUCTIONS_ACTION, INSTRUCTIONS_TOPIC, LATCHED_READER_QOS,
    SUMMARY_QOS,
)

NS = "/hcrl_action"
# 20 visits: a few hundred rounds, so a cancel sent after its first steps always meets the episode running
LONG_LIST = "; ".join(["Visit cow", "Visit pig", "Visit tree", "Visit rock"] * 5)


def _node(process, module, **params):
    args = ["--ros-args", "-r", f"__ns:={NS}"]
    for name, value in params.items():
        args += ["-p", f"{name}:={value}"]
    return process.python("-m", f"hcrl_ros.ros.{module}", *args, name=module)


def _send(process, *args, name="hcrl-send"):
    return process.python("-m", "hcrl_ros.cli", "send", *args, name=name)


def test_goals_run_one_episode_each_report_every_step_and_cancel_cleanly(process, ros_context, make_node):
    from action_msgs.msg import GoalStatus
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor

    # Two `hcrl send` runs whose start-up overlaps the system's: no server at all, and an invalid list.
    nobody = _send(process, "Visit cow", "--namespace", "/hcrl_nobody", "--server-timeout", "2", name="send-nobody")
    invalid = _send(process, "Fly cow", "--namespace", NS, "--server-timeout", "60", name="send-invalid")
    # action_timeout: the env must not abort the stalled episode of the cancel check by itself
    _node(process, "env_node", action_timeout=60.0, status_period=0.0)
    _node(process, "subtask_controller_node", status_period=0.0)
    meta = _node(process, "meta_controller_node", status_period=0.0)

    node = make_node("goal_client", namespace=NS)
    summaries, lists = {}, {}
    node.create_subscription(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, lambda m: summaries.setdefault(m.episode, m),
                             SUMMARY_QOS)
    node.create_subscription(M.InstructionList, INSTRUCTIONS_TOPIC, lambda m: lists.setdefault(m.episode, m),
                             LATCHED_READER_QOS)  # keep_all: the env runs several episodes between two spins
    client = ActionClient(node, ExecuteInstructions, EXECUTE_INSTRUCTIONS_ACTION,
                          feedback_sub_qos_profile=ACTION_FEEDBACK_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)

    spin_until = partial(qos_spin_until, ex)

    def send_goal(text, max_steps=0):
        feedback = []
        sent, _ = send_goal_with_feedback(node, client, ExecuteInstructions,
                                          ExecuteInstructions.Goal(instructions=text, max_steps=max_steps),
                                          feedback.append)
        assert spin_until(sent.done, 30), f"no answer to goal {text!r}"
        return sent.result(), feedback

    def result_of(handle):
        future = handle.get_result_async()
        assert spin_until(future.done, 60), "no result"
        return future.result().status, future.result().result

    try:
        assert nobody.wait(60) == 2
        assert "no action server /hcrl_nobody/execute_instructions after 2 s" in nobody.output()
        assert invalid.wait(90) == 2, invalid.output()
        assert "invalid goal: instruction 'Fly cow': unknown verb 'fly'" in invalid.output()
        assert client.wait_for_server(timeout_sec=30)
        assert spin_until(lambda: len(summaries) >= 1, 60), "no episode ran"

        # A goal ends the episode in progress and runs one episode with its list, its own step limit.
        handle, feedback = send_goal("Visit cow; Pick up milk", max_steps=200)
        assert handle.accepted
        status, result = result_of(handle)
        assert (status, result.reason, result.success) == (GoalStatus.STATUS_SUCCEEDED, "success", True)
        e = result.episode
        assert spin_until(lambda: e in summaries and e in lists and len(feedback) >= result.steps, 20), (
            e in summaries, e in lists, len(feedback), result.steps)
        summary = summaries[e]
        assert not summary.aborted and summary.success
        assert (summary.steps, summary.episode_return, summary.instructions_completed, summary.num_instructions) \
            == (result.steps, result.episode_return, result.instructions_completed, result.num_instructions) \
            == (result.steps, result.episode_return, 2, 2)
        assert summaries[e - 1].aborted and summaries[e - 1].abort_reason == "preempted by goal"
        assert (list(lists[e].texts), lists[e].max_steps) == (["Visit cow", "Pick up milk"], 200)
        assert [(f.episode, f.step) for f in feedback] == [(e, s) for s in range(1, result.steps + 1)]
        last = feedback[-1]
        assert (last.episode_return, last.instructions_completed, last.current_instruction) == \
            (result.episode_return, 2, 2)
        # each step names the instruction in force (the first step may already have visited the cow: the map is
        # the one of whichever episode number the goal got)
        texts = ["Visit cow", "Pick up milk"]
        assert all(f.current_instruction_text == texts[f.current_instruction]
                   for f in feedback if f.current_instruction < 2)
        assert feedback[0].current_instruction == feedback[0].instructions_completed <= 1

        # A list of 50, longer than any split's: the step limit is the env's split's (train: 60 for 4) scaled.
        handle, feedback = send_goal("; ".join(["Visit cow"] * 25 + ["Visit pig"] * 25))
        status, result = result_of(handle)
        assert (status, result.reason, result.instructions_completed, result.num_instructions) == \
            (GoalStatus.STATUS_SUCCEEDED, "success", 50, 50)
        assert spin_until(lambda: result.episode in lists, 20)
        assert (len(lists[result.episode].texts), lists[result.episode].max_steps) == (50, 750)

        # Bad goals are accepted, finished at once with the parse error, and run nothing.
        for text, error in (("Visit moon", "instruction 'Visit moon': unknown object 'moon'"),
                            ("  ", "empty instruction list"),
                            ("; ".join(["Visit cow"] * 51), "an instruction list holds 1..50 instructions, got 51"),
                            ("Transform all cow; Visit cow", "cannot be solved in the unforgiving world")):
            handle, _ = send_goal(text)
            assert handle.accepted
            status, result = result_of(handle)
            assert status == GoalStatus.STATUS_ABORTED and result.reason.startswith("invalid: ")
            assert error in result.reason, result.reason

        # Ctrl-C on `hcrl send` cancels its goal mid-episode; a goal sent meanwhile is rejected.
        long_run = _send(process, LONG_LIST, "--max-steps", "1000", "--namespace", NS, name="send-long")
        long_run.wait_for_output(r"step 2: ", timeout=60)
        os.kill(meta.pid, signal.SIGSTOP)  # the episode stalls: no subtask, no action
        try:
            handle, _ = send_goal("Visit cow")
            assert not handle.accepted
            long_run.interrupt()
            assert long_run.wait(30) == 130, long_run.output()
        finally:
            os.kill(meta.pid, signal.SIGCONT)
        out = long_run.output()
        match = re.search(r"result: canceled: episode (\d+), (\d+) steps, return (\S+), (\d+)/20 instructions", out)
        assert match, out
        e, steps = int(match.group(1)), int(match.group(2))
        assert spin_until(lambda: e in summaries, 20)
        assert summaries[e].aborted and summaries[e].abort_reason == "canceled" and summaries[e].steps == steps >= 2
        assert f"episode {e} step {steps}: " in out

        # The next goal runs and succeeds; `hcrl send` prints every step and the result, and exits 0.
        after = _send(process, "Visit cow", "--namespace", NS, name="send-after-cancel")
        assert after.wait(90) == 0, after.output()
        out = after.output()
        match = re.search(r"result: success: episode (\d+), (\d+) steps, return (\S+), 1/1 instructions", out)
        assert match, out
        e, steps = int(match.group(1)), int(match.group(2))
        assert re.findall(rf"^episode {e} step (\d+): ", out, flags=re.M) == [str(s) for s in range(1, steps + 1)]
        assert spin_until(lambda: e in summaries, 20)
        assert summaries[e].success and summaries[e].steps == steps
        assert f"return {summaries[e].episode_return:+.2f}" in match.group(0)
    finally:
        client.destroy()
        ex.shutdown()
