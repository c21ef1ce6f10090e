"""`hcrl run`: start the system (env, meta controller, subtask controller, and a recorder with --bag) as
separate processes, wait for N episode summaries, stop everything cleanly, print the results.

Each node runs as `python -m hcrl_ros.ros.<node> --ros-args -r __ns:=<namespace> -p ...`, in a session
(process group) of its own, with its output in a log file under --log-dir (default: a new temporary
directory); a node dies with `hcrl run` (PR_SET_PDEATHSIG) even if `hcrl run` is killed. The environment
(ROS_DOMAIN_ID, ...) is passed on unchanged, except that discovery is kept to this machine
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) unless ROS_AUTOMATIC_DISCOVERY_RANGE or ROS_LOCALHOST_ONLY is set:
anyone who can reach the nodes can publish to them (README.md, trust model).

Stopping (after N summaries, on SIGINT / SIGTERM, on a timeout, or when a node exits early): stop_system,
node by node in the order that loses nothing (SIGINT, SIGKILL after --stop-timeout seconds): the env first
(no new round starts; it publishes the aborted summary, reason "shutdown", of an episode in flight and
waits for its acknowledgement), then the controllers (their answers to its last observation are out), the
recorder last (it drains what has arrived, then finishes its bag, with a longer grace period). The results
include the interrupted episode. Exit status: 0 done, 1 a node failed or the timeout passed, 130
interrupted.

This process also runs a small monitor node in the namespace that subscribes to `episode_summary`. With
--trajectory the env node appends every episode's applied actions and rewards to <log dir>/trajectory.jsonl
(its `trajectory_log` parameter), and the JSON holds them, with a digest. A recorder is a passive
subscriber of every round topic: the nodes are told (`observers`) to have it matched before an episode's
first round, so it misses nothing.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hcrl_ros.options import WORLDS
from hcrl_ros.processes import StopSignals, die_with_parent

STOP_TIMEOUT = 10.0  # the env may wait 3.5 s for acknowledgements of its last messages (node_common)
RECORDER_STOP_TIMEOUT = 20.0


def _ros_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        # a YAML string (so "Visit cow; ..." or "3" stay strings); ROS parses -p values as YAML
        return json.dumps(value)
    return str(value)


def node_command(module: str, namespace: str, params: dict) -> list[str]:
    cmd = [sys.executable, "-u", "-m", f"hcrl_ros.ros.{module}", "--ros-args", "-r", f"__ns:={namespace}"]
    for name, value in params.items():
        cmd += ["-p", f"{name}:={_ros_value(value)}"]
    return cmd


class NodeProcess:
    """A node's process; `name` picks its stop stage (stop_system), `log_name` its log file (default `name`: a
    restarted node logs beside its predecessor)."""

    def __init__(self, name: str, cmd: list[str], log_dir: Path, log_name: str | None = None):
        self.name, self.cmd = name, cmd
        self.log_path = log_dir / f"{log_name or name}.log"
        self._log = open(self.log_path, "wb")
        self.popen = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                      start_new_session=True, preexec_fn=die_with_parent)

    def running(self) -> bool:
        return self.popen.poll() is None

    def signal(self, sig) -> None:
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def wait(self, timeout: float) -> int | None:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def close(self):
        if not self._log.closed:
            self._log.close()


def stop_processes(procs: list[NodeProcess], timeout: float) -> dict[str, int]:
    """SIGINT every process (whole group), wait up to `timeout` s in all, SIGKILL what is left."""
    for p in procs:
        if p.running():
            p.signal(signal.SIGINT)
    deadline = time.monotonic() + timeout
    codes = {}
    for p in procs:
        code = p.wait(max(0.0, deadline - time.monotonic()))
        if code is None:
            p.signal(signal.SIGKILL)
            code = p.wait(10)
        p.signal(signal.SIGKILL)  # anything the node left behind in its group
        codes[p.name] = code
        p.close()
    return codes


def _stop_stage(name: str) -> int:
    return {"env": 0, "recorder": 2}.get(name, 1)


def stop_system(procs: list[NodeProcess], timeout: float) -> dict[str, int]:
    """stop_processes stage by stage: the env, then the controllers, then the recorder (with
    RECORDER_STOP_TIMEOUT), each stage once the one before has exited (see the module doc)."""
    codes = {}
    for stage in range(3):
        group = [p for p in procs if _stop_stage(p.name) == stage]
        codes.update(stop_processes(group, RECORDER_STOP_TIMEOUT if stage == 2 else timeout))
    return codes


def keep_discovery_local() -> None:
    """ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST for the nodes and this process's monitor, unless the user set
    the range (README.md, trust model)."""
    if "ROS_AUTOMATIC_DISCOVERY_RANGE" not in os.environ and "ROS_LOCALHOST_ONLY" not in os.environ:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


class Monitor:
    """A node of this process: episode summaries, the first copy of each, with the wall-clock time it came
    (`received_at`, time.time())."""

    def __init__(self, namespace: str):
        import rclpy
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        import hcrl_msgs.msg as M
        from hcrl_ros.ros import qos as Q

        from rclpy.context import Context

        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node("run_monitor", namespace=namespace, context=self.context)
        self.summaries: dict[int, object] = {}
        self.received_at: dict[int, float] = {}
        self.order: list[int] = []
        self.node.create_subscription(M.EpisodeSummary, Q.EPISODE_SUMMARY_TOPIC, self._on_summary, Q.SUMMARY_QOS)
        from rclpy.experimental import EventsExecutor

        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_summary(self, msg):
        if msg.episode not in self.summaries:
            self.summaries[msg.episode] = msg
            self.received_at[msg.episode] = time.time()
            self.order.append(msg.episode)

    def spin_once(self, timeout: float) -> None:
        self.executor.spin_once(timeout_sec=timeout)

    def drain(self, quiet: float = 0.2) -> None:
        """Take the summaries already received (the env's last one, after it was stopped), until none has come
        for `quiet` s."""
        count = -1
        while count != len(self.summaries):
            count = len(self.summaries)
            deadline = time.monotonic() + quiet
            while len(self.summaries) == count and time.monotonic() < deadline:
                self.spin_once(0.02)

    def close(self):
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def trajectory_digest(actions, rewards) -> str:
    """16 hex digits of sha256 over the actions (int64) and rewards (float32) of an episode."""
    return hashlib.sha256(np.asarray(actions, np.int64).tobytes()
                          + np.asarray(rewards, np.float32).tobytes()).hexdigest()[:16]


def read_trajectories(path: Path) -> dict[int, dict]:
    """episode -> {"actions", "rewards", "digest"} from an env node's trajectory_log file."""
    out = {}
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return out
    for line in lines:
        try:
            d = json.loads(line)
        except ValueError:
            continue  # a line cut by a kill
        out[int(d["episode"])] = {"actions": d["actions"], "rewards": d["rewards"],
                                  "digest": trajectory_digest(d["actions"], d["rewards"])}
    return out


def make_log_dir(given: str | None, prefix: str) -> Path:
    """The --log-dir given (made if need be), or a new temporary directory whose name starts with `prefix`."""
    log_dir = Path(given) if given else Path(tempfile.mkdtemp(prefix=prefix))
    log_dir.mkdir(parents=True, exist_ok=True)
    return log_dir


def holds_files(directory: Path) -> bool:
    """Whether `directory` exists and is not empty (a bag directory never takes a second recording)."""
    return directory.exists() and any(directory.iterdir())


def _summary_line(d: dict) -> str:
    if d["aborted"]:
        state = f"ABORTED ({d['abort_reason']})"
    else:
        state = "success" if d["success"] else "failure"
    return (f"episode {d['episode']}: return {d['episode_return']:+.2f}, {state}, {d['steps']} steps, "
            f"{d['instructions_completed']}/{d['num_instructions']} instructions")


def _argument_error(args) -> str | None:
    """What is wrong with the command line's numbers and combinations (None: nothing)."""
    if args.episodes < 1:
        return "--episodes must be at least 1"
    if args.world == "3d" and (args.learned or "learned" in (args.meta_policy, args.subtask_policy)):
        return ("no learned controller of the 3D world exists yet (--world 3d runs the scripted meta "
                "controller and the subtask expert)")
    if args.batch < 1:
        return "--batch must be at least 1"
    if args.batch > 1 and (args.world == "3d" or args.trajectory):
        return "--batch > 1 runs the 2D worlds only, without --trajectory"
    if args.image_rate < 0:
        return "--image-rate must be >= 0 (0: no view/image)"
    return None


def _node_specs(args, bag: Path | None, trajectory_log: Path) -> list[tuple[str, str, dict]]:
    """(name, module, parameters) of each node to start, in starting order; fills in args' policies and
    checkpoints left to their defaults."""
    observers = 1 if bag else 0  # passive subscribers of every round topic
    env_params = {"world": args.world, "split": args.split, "seed": args.seed, "episodes": args.episodes,
                  "action_timeout": args.action_timeout, "observers": observers, "image_rate": args.image_rate,
                  "batch": args.batch, "summary_subscribers": 1 + observers}  # the monitor (+ the recorder)
    if args.trajectory:
        env_params["trajectory_log"] = str(trajectory_log)
    if args.instructions:
        env_params["instructions"] = args.instructions
    if args.num_instructions:
        env_params["num_instructions"] = args.num_instructions
    if args.max_steps:
        env_params["max_steps"] = args.max_steps
    if args.learned:  # the shipped learned agent, wherever the user did not name a policy or checkpoint
        args.meta_policy = args.meta_policy or "learned"
        args.subtask_policy = args.subtask_policy or "learned"
        args.meta_checkpoint = args.meta_checkpoint or LEARNED_META_CHECKPOINT
        args.subtask_checkpoint = args.subtask_checkpoint or LEARNED_SUBTASK_CHECKPOINT
    args.meta_policy, args.subtask_policy = args.meta_policy or "scripted", args.subtask_policy or "expert"
    meta_params = {"policy": args.meta_policy, "enemy_aware": not args.shortest_path, "observers": observers,
                   "max_batch": args.batch}
    sub_params = {"policy": args.subtask_policy, "observers": observers}
    if args.meta_checkpoint:
        meta_params["checkpoint"] = args.meta_checkpoint
    if args.subtask_checkpoint:
        sub_params["checkpoint"] = args.subtask_checkpoint
    specs = [("recorder", "recorder_node", {"bag_path": str(bag)})] if bag else []
    return specs + [("meta_controller", "meta_controller_node", meta_params),
                    ("subtask_controller", "subtask_controller_node", sub_params),
                    ("env", "env_node", env_params)]


def _print_started(procs: list[NodeProcess], namespace: str, log_dir: Path) -> None:
    pids = ", ".join(f"{p.name} {p.popen.pid}" for p in procs)
    discovery = (os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
                 or f"ROS_LOCALHOST_ONLY={os.environ.get('ROS_LOCALHOST_ONLY', '')}")
    print(f"hcrl run: {len(procs)} nodes in {namespace} (ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}, "
          f"discovery {discovery}; pids: {pids}), logs in {log_dir}", file=sys.stderr, flush=True)


class _ProgressReport:
    """Called after each spin: prints the summary line of each episode that has ended since (to stderr; with
    --json only when --progress asks for it)."""

    def __init__(self, monitor: Monitor, args):
        self.monitor, self.args = monitor, args
        self.reported = 0

    def __call__(self) -> None:
        from hcrl_ros.ros.convert import summary_to_dict

        monitor = self.monitor
        while self.reported < min(len(monitor.order), self.args.episodes):
            d = summary_to_dict(monitor.summaries[monitor.order[self.reported]])
            if not self.args.json or self.args.progress:
                print(f"hcrl run: {_summary_line(d)}", file=sys.stderr, flush=True)
            self.reported += 1


def _wait_for_episodes(monitor: Monitor, procs: list[NodeProcess], args, stop, start: float, log_dir: Path,
                       report_progress: _ProgressReport) -> str | None:
    """Spin the monitor until the episodes are done or `stop`; returns why the run failed (None: it did not)."""
    while len(monitor.summaries) < args.episodes:
        if stop:
            break
        monitor.spin_once(0.05)
        report_progress()
        dead = [p for p in procs if not p.running()]
        if dead:
            p = dead[0]
            return f"{p.name} node exited with code {p.popen.returncode}:\n{p.tail()}"
        if args.timeout and time.monotonic() - start > args.timeout:
            return (f"timed out after {args.timeout:g} s with {len(monitor.summaries)}/{args.episodes} "
                    f"episode summaries (logs in {log_dir})")
    return None


def _received_episodes(monitor: Monitor, args, trajectory_log: Path) -> tuple[list[dict], list]:
    """The first --episodes summaries the monitor received: as dicts (with their trajectories under
    --trajectory), and as the messages."""
    from hcrl_ros.ros.convert import summary_to_dict

    trajectories = read_trajectories(trajectory_log) if args.trajectory else {}
    episodes, messages = [], []
    for e in monitor.order[: args.episodes]:
        messages.append(monitor.summaries[e])
        d = summary_to_dict(monitor.summaries[e])
        if args.trajectory:
            d.update(trajectories.get(e, {"actions": None, "rewards": None, "digest": None}))
        episodes.append(d)
    return episodes, messages


def _rounds_per_s(summaries: list) -> float | None:
    """Rounds between the first and the last summary, by the env's own clock."""
    from hcrl_ros.ros.convert import stamp_seconds

    if len(summaries) >= 2:
        dt = stamp_seconds(summaries[-1].header.stamp) - stamp_seconds(summaries[0].header.stamp)
        if dt > 0:
            return sum(int(m.steps) for m in summaries[1:]) / dt
    return None


def _print_table(result: dict, rate: float | None, elapsed: float) -> None:
    episodes = result["episodes"]
    print(f"{'episode':>7} {'return':>8} {'success':>7} {'steps':>5} {'instructions':>12} {'aborted':>7}")
    for d in episodes:
        print(f"{d['episode']:>7} {d['episode_return']:>8.2f} {'yes' if d['success'] else 'no':>7} "
              f"{d['steps']:>5} {str(d['instructions_completed']) + '/' + str(d['num_instructions']):>12} "
              f"{(d['abort_reason'] or 'yes') if d['aborted'] else 'no':>7}")
    if any(not d["aborted"] for d in episodes):
        print(f"{len(episodes)} episodes: mean return {result['mean_return']:+.2f}, success "
              f"{100 * result['success_rate']:.0f}%, aborted {result['aborted_episodes']}"
              + (f", {result['rounds_per_s']:.0f} {'rounds' if result['batch'] == 1 else 'env steps'}/s" if rate
                 else "") + f", {elapsed:.1f} s")
    print(f"bag: {result['bag']}" if result["bag"] else "bag: none (use --bag DIR to record)")
    print(f"logs: {result['log_dir']}")


def main(args) -> int:
    error = _argument_error(args)
    if error:
        print(f"hcrl run: {error}", file=sys.stderr)
        return 2
    namespace = "/" + args.namespace.strip("/")
    log_dir = make_log_dir(args.log_dir, "hcrl-run-")
    bag = Path(args.bag).resolve() if args.bag else None
    if bag and holds_files(bag):
        print(f"hcrl run: bag directory {bag} exists and is not empty", file=sys.stderr)
        return 2

    stop = StopSignals().install()
    keep_discovery_local()
    monitor = Monitor(namespace)
    trajectory_log = log_dir / "trajectory.jsonl"
    if args.trajectory:
        trajectory_log.unlink(missing_ok=True)
    specs = _node_specs(args, bag, trajectory_log)
    procs: list[NodeProcess] = []
    start = time.monotonic()
    failure = None
    report_progress = _ProgressReport(monitor, args)
    try:
        for name, module, params in specs:
            procs.append(NodeProcess(name, node_command(module, namespace, params), log_dir))
        if not args.json or args.progress:
            _print_started(procs, namespace, log_dir)
        failure = _wait_for_episodes(monitor, procs, args, stop, start, log_dir, report_progress)
    finally:
        codes = stop_system(procs, args.stop_timeout)
        monitor.drain()  # the summaries of the last spin, and the env's of an interrupted episode
        report_progress()
        episodes, summaries = _received_episodes(monitor, args, trajectory_log)
        monitor.close()
        stop.restore()

    elapsed = time.monotonic() - start
    rate = _rounds_per_s(summaries)
    interrupted = bool(stop)
    finished = [d for d in episodes if not d["aborted"]]
    result = {
        "namespace": namespace,
        "episodes": episodes,
        "requested_episodes": args.episodes,
        "completed_episodes": len(episodes),
        "aborted_episodes": sum(d["aborted"] for d in episodes),
        "mean_return": round(float(np.mean([d["episode_return"] for d in finished])), 4) if finished else None,
        "success_rate": round(float(np.mean([d["success"] for d in finished])), 4) if finished else None,
        "rounds_per_s": round(rate, 1) if rate else None,  # environment steps/s (every episode's, at any batch)
        "batch": args.batch,
        "seconds": round(elapsed, 2),
        "bag": str(bag) if bag else None,
        "log_dir": str(log_dir),
        "exit_codes": codes,
        "pids": {p.name: p.popen.pid for p in procs},
        "interrupted": interrupted,
        "error": failure,
    }
    if args.json:
        print(json.dumps(result))
    else:
        _print_table(result, rate, elapsed)
    if failure:
        print(f"hcrl run: {failure}", file=sys.stderr)
        return 1
    if interrupted:
        print("hcrl run: interrupted; all nodes stopped", file=sys.stderr)
        return 130
    return 0


LEARNED_META_CHECKPOINT = "models/meta_controller_ac.pt"  # the best on reward (models/README.md)
LEARNED_SUBTASK_CHECKPOINT = "models/subtask_controller.pt"


def add_arguments(parser) -> None:
    parser.add_argument("--episodes", type=int, default=3, help="episodes to run (default 3)")
    parser.add_argument("--split", default="train", help="task split: train, validation, test1..test4 (default train)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--instructions", default=None, metavar="LIST",
                        help="a fixed instruction list, e.g. 'Visit cow; Pick up all milk'")
    parser.add_argument("--num-instructions", type=int, default=0, metavar="K",
                        help="list length, 1..50 (default: the split's maximum)")
    parser.add_argument("--max-steps", type=int, default=0,
                        help="step limit (default: the split's, scaled for lists longer than its maximum)")
    parser.add_argument("--world", default="original", choices=WORLDS,
                        help="original or forgiving: the 2D grid world; 3d: the 3D block world, its first-person "
                             "image on camera/image_raw (docs/design.md §8; splits train, test1, test2; the "
                             "scripted meta controller and the subtask expert). Default original")
    parser.add_argument("--batch", type=int, default=1, metavar="B",
                        help="episodes the env steps together (default 1): B > 1 runs the batched rounds, one "
                             "message per round carrying B episodes (docs/design.md §2; 2D worlds)")
    parser.add_argument("--bag", default=None, metavar="DIR", help="record every topic into this bag directory")
    parser.add_argument("--image-rate", type=float, default=0.0, metavar="HZ",
                        help="publish the rendered view on view/image at most HZ times a second (recorded with "
                             "--bag; default 0: off, as each picture costs 10-40 ms of the env's time and "
                             "1.4 MB raw; `hcrl render --bag` draws any recorded episode without it)")
    parser.add_argument("--json", action="store_true", help="print one JSON object (progress: see --progress)")
    parser.add_argument("--progress", action="store_true", help="with --json: still print progress on stderr")
    parser.add_argument("--trajectory", action="store_true",
                        help="also report every step's action and reward, as the env applied them "
                             "(in the JSON, with a digest)")
    parser.add_argument("--learned", action="store_true",
                        help=f"the shipped learned agent: --meta-policy learned --meta-checkpoint "
                             f"{LEARNED_META_CHECKPOINT} --subtask-policy learned --subtask-checkpoint "
                             f"{LEARNED_SUBTASK_CHECKPOINT}")
    parser.add_argument("--meta-policy", default=None, help="meta controller policy (default scripted)")
    parser.add_argument("--subtask-policy", default=None, help="subtask controller policy (default expert)")
    parser.add_argument("--meta-checkpoint", default=None, help="checkpoint of a learned meta controller")
    parser.add_argument("--subtask-checkpoint", default=None, help="checkpoint of a learned subtask controller")
    parser.add_argument("--shortest-path", action="store_true",
                        help="scripted meta controller ignores enemies (Shortest-Path); default Near-Optimal")
    parser.add_argument("--namespace", default="/hcrl", help="ROS namespace of the nodes (default /hcrl)")
    parser.add_argument("--action-timeout", type=float, default=3.0,
                        help="env aborts an episode when no action comes within this many s (default 3)")
    parser.add_argument("--timeout", type=float, default=300.0,
                        help="give up after this many seconds (default 300; 0: never)")
    parser.add_argument("--stop-timeout", type=float, default=STOP_TIMEOUT,
                        help=f"SIGKILL a node this many s after SIGINT (default {STOP_TIMEOUT:g})")
    parser.add_argument("--log-dir", default=None, help="node logs (default: a new temporary directory)")
