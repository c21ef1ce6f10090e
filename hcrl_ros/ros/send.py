"""`hcrl send`: give the agent a task through the env node's `execute_instructions` action (docs/design.md §2).

    hcrl send "Visit cow; Pick up all milk" [--max-steps N] [--namespace /hcrl] [--timeout S]

Waits for the action server (--server-timeout) and then DISCOVERY_SETTLE s more, sends the goal, prints one line
per step of its episode (the action's feedback) and then the result. Ctrl-C (or --timeout) cancels the goal and
waits for its result.

Exit status: 0 every instruction done; 1 the episode did not succeed (step limit, aborted, canceled from
elsewhere), --timeout passed or the server went away; 2 the goal was not run (an invalid instruction list,
rejected because another goal runs, no server); 130 interrupted (the goal canceled).

rclpy is imported only when the command runs (`hcrl --help` stays light).
"""
from __future__ import annotations

import os
import sys
import time

from hcrl_ros.processes import StopSignals

SERVER_CHECK_PERIOD = 0.5  # seconds between checks that the action server is still there
CANCEL_TIMEOUT = 10.0      # seconds to wait for a canceled goal's result
FEEDBACK_DRAIN = 2.0       # seconds to wait, after the result, for feedback still in flight
INVALID = "invalid: "      # the result reason's prefix for a goal that was not run
# Seconds between finding the server and sending the goal. The server answers only once its reply writer has
# matched our reply reader (Fast DDS waits 100 ms, then drops the answer: "client will not receive response");
# that match can trail the one server_is_ready() sees, by more than 100 ms on a loaded machine (a CI run).
DISCOVERY_SETTLE = 1.0


def feedback_line(f) -> str:
    return (f"episode {f.episode} step {f.step}: instruction {f.current_instruction} "
            f"{f.current_instruction_text!r}, {f.instructions_completed} completed, return {f.episode_return:+.2f}")


def result_line(r) -> str:
    return (f"result: {r.reason}: episode {r.episode}, {r.steps} steps, return {r.episode_return:+.2f}, "
            f"{r.instructions_completed}/{r.num_instructions} instructions")


def main(args) -> int:
    import rclpy
    from rclpy.action import ActionClient
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    from hcrl_msgs.action import ExecuteInstructions
    from hcrl_ros.ros.qos import ACTION_FEEDBACK_QOS, EXECUTE_INSTRUCTIONS_ACTION, resolve_topic

    if not 0 <= args.max_steps <= 65535:
        print(f"hcrl send: --max-steps must be in 0..65535, got {args.max_steps}", file=sys.stderr)
        return 2
    namespace = "/" + args.namespace.strip("/")
    server = resolve_topic(EXECUTE_INSTRUCTIONS_ACTION, namespace)
    stop = StopSignals().install()
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = Node(f"send_{os.getpid()}", namespace=namespace, context=context)
    client = ActionClient(node, ExecuteInstructions, EXECUTE_INSTRUCTIONS_ACTION,
                          feedback_sub_qos_profile=ACTION_FEEDBACK_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        return _send(args, server, node, client, executor, stop, ExecuteInstructions)
    finally:
        client.destroy()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        stop.restore()


def send_goal_with_feedback(node, client, action, goal, on_feedback):
    """client.send_goal_async(goal), its feedback delivered to on_feedback(feedback) by a subscription of our
    own on the action's feedback topic: rclpy's ActionClient drops the feedback callback once the result has
    come, so feedback still queued then (an episode of fast steps) would be lost. Returns (future, the
    subscription, to destroy after the last feedback)."""
    from uuid import uuid4

    from unique_identifier_msgs.msg import UUID

    from hcrl_ros.ros.qos import ACTION_FEEDBACK_QOS, EXECUTE_INSTRUCTIONS_ACTION

    goal_uuid = UUID(uuid=list(uuid4().bytes))
    wanted = bytes(goal_uuid.uuid)

    def on_message(msg):
        if bytes(msg.goal_id.uuid) == wanted:
            on_feedback(msg.feedback)

    sub = node.create_subscription(action.Impl.FeedbackMessage, f"{EXECUTE_INSTRUCTIONS_ACTION}/_action/feedback",
                                   on_message, ACTION_FEEDBACK_QOS)
    return client.send_goal_async(goal, goal_uuid=goal_uuid), sub


def _send(args, server: str, node, client, executor, stop: StopSignals, action) -> int:
    from action_msgs.msg import GoalStatus

    from hcrl_ros.ros.qos import wait_until

    if not wait_until(lambda: client.server_is_ready() or stop, args.server_timeout, 0.05):
        print(f"hcrl send: no action server {server} after {args.server_timeout:g} s (is the env node running "
              "in this namespace and ROS domain?)", file=sys.stderr)
        return 2
    wait_until(lambda: stop, DISCOVERY_SETTLE, 0.05)  # DDS matches in its own threads
    if stop:
        return 130
    start = time.monotonic()
    last_step = {"step": -1}

    def on_feedback(feedback):
        last_step["step"] = feedback.step
        print(feedback_line(feedback), flush=True)

    goal = action.Goal(instructions=args.instructions, max_steps=args.max_steps)
    sent, _ = send_goal_with_feedback(node, client, action, goal, on_feedback)
    if not _spin_until(executor, sent.done, client, server, args.server_timeout):
        return 1
    handle = sent.result()
    if not handle.accepted:
        print(f"hcrl send: goal rejected by {server}: it runs one goal at a time, and another one runs",
              file=sys.stderr)
        return 2
    print(f"hcrl send: goal accepted by {server}", file=sys.stderr, flush=True)
    result = handle.get_result_async()
    canceled_because = None
    cancel_deadline = float("inf")
    next_check = time.monotonic() + SERVER_CHECK_PERIOD
    while not result.done():
        executor.spin_once(timeout_sec=0.05)
        now = time.monotonic()
        if canceled_because is None and (stop or (args.timeout and now - start > args.timeout)):
            canceled_because = "interrupted" if stop else f"timed out after {args.timeout:g} s"
            print(f"hcrl send: {canceled_because}; canceling the goal", file=sys.stderr, flush=True)
            handle.cancel_goal_async()
            cancel_deadline = now + CANCEL_TIMEOUT
        if now > cancel_deadline:
            print(f"hcrl send: no result {CANCEL_TIMEOUT:g} s after the cancel request", file=sys.stderr)
            return 130 if stop else 1
        if now > next_check:
            next_check = now + SERVER_CHECK_PERIOD
            if not client.server_is_ready():
                print(f"hcrl send: the action server {server} went away before the result", file=sys.stderr)
                return 1
    response = result.result()
    if response.status == GoalStatus.STATUS_UNKNOWN:
        print(f"hcrl send: {server} knows no result for the goal", file=sys.stderr)
        return 1
    r = response.result
    if r.reason.startswith(INVALID):
        print(f"hcrl send: invalid goal: {r.reason[len(INVALID):]}", file=sys.stderr)
        return 2
    # Feedback and result travel on different channels: print the steps still in flight first.
    _spin_until(executor, lambda: r.steps == 0 or last_step["step"] >= r.steps, client, server, FEEDBACK_DRAIN,
                quiet=True)
    print(result_line(r), flush=True)
    if canceled_because == "interrupted":
        return 130
    return 0 if r.success else 1


def _spin_until(executor, predicate, client, server: str, timeout: float, quiet: bool = False) -> bool:
    """Spin until `predicate()` holds (True), or `timeout` s pass or the server goes away (False)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline or not client.server_is_ready():
            if not quiet:
                print(f"hcrl send: no answer from {server} within {timeout:g} s", file=sys.stderr)
            return False
        executor.spin_once(timeout_sec=0.05)
    return True


def add_arguments(parser) -> None:
    parser.add_argument("instructions", metavar="INSTRUCTIONS",
                        help="the instruction list, instructions separated by ';' or newlines, e.g. "
                             "'Visit cow; Pick up all milk' (docs/design.md §3)")
    parser.add_argument("--max-steps", type=int, default=0,
                        help="step limit of the episode (default 0: the env's, i.e. its split's, Table 8)")
    parser.add_argument("--namespace", default="/hcrl", help="ROS namespace of the env node (default /hcrl)")
    parser.add_argument("--timeout", type=float, default=0.0,
                        help="cancel the goal after this many seconds (default 0: never)")
    parser.add_argument("--server-timeout", type=float, default=10.0,
                        help="give up (exit 2) when no action server answers within this many seconds (default 10)")
