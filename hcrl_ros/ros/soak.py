"""`hcrl soak`: N episodes through the nodes with the recorder, a node of each kind killed (SIGKILL) and
restarted once on the way, then every recorded episode checked with an independent reader (rosbags).

The system is `hcrl run`'s (run.py: NodeProcess, node_command, stop_system, Monitor). At the fractions of
`--kill-at` of the episodes (summaries seen by the monitor), in the order env, meta controller, subtask
controller, recorder, that node is SIGKILLed `KILL_DELAY` s into the next episode and started again:
- the env again with `first_episode` after the last episode it started, so episode numbers stay unique;
  the episode it had in flight has no summary (the soak marks it `killed: env`);
- a controller: the env aborts the episode in flight after `action_timeout` (its summary says why) and
  starts the next one once the restarted node is matched;
- the recorder into a new bag (`segment_<k>` under --bag: a bag directory never takes a second recorder);
  the killed one's bag is completed with `hcrl bag repair` (bags.repair_bag) so that rosbags reads it. The
  episodes in flight while no recorder ran are marked `killed: recorder`.
A kill's *window* runs from KILL_MARGIN s before the SIGKILL (for the recorder its flush period more: the
chunk in progress) to the moment the restarted node's endpoints are all in the graph again (for the
recorder: until its bag holds a message of each round topic, as it matches each publisher in turn); an episode whose
span (from the previous summary to its own, by the monitor's clock) meets a window is *hit* by that kill. A
kill waits until the last one's window is over, so windows never share an episode; a run that ends before
all its kills fails.

The check (check_bags; rosbags only, not hcrl_ros.bags' reader): per episode, observations of steps 0..n, each
once, of one env run, done only at the last; termination, subtask and action for every step but a done or
aborted last one; the episode's instruction list; its summary, its steps / return / success those of the
last observation (the return also the sum of the recorded rewards), an aborted one with a reason. Copies of
one (topic, episode, step) are compared by content (_Copies): the same content received again is a re-send
(the env's `resend_period`, and the controllers' answers to it), in a later bag the latched history, and
anything else (other content, one receipt written twice) a duplicate. An episode that is not whole is *lost*
unless a kill hit it; lost, duplicated and aborted_without_kill must all be 0 (exit status 1 otherwise),
and the restarted env must have been served.
"""
from __future__ import annotations

import hashlib
import json
import signal
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path
from types import SimpleNamespace

from hcrl_ros.processes import StopSignals
from hcrl_ros.ros.run import (
    STOP_TIMEOUT, Monitor, NodeProcess, holds_files, keep_discovery_local, make_log_dir, node_command, stop_system,
)

KILL_ORDER = ("env", "meta_controller", "subtask_controller", "recorder")
MODULES = {"env": "env_node", "meta_controller": "meta_controller_node",
           "subtask_controller": "subtask_controller_node", "recorder": "recorder_node"}
KILL_DELAY = 0.05      # s after a summary: the kill lands inside the next episode, not between two
KILL_MARGIN = 0.5      # s before a kill that its window starts (messages in flight)
FLUSH_PERIOD = 1.0     # the recorder's default flush period: a SIGKILL loses the chunk in progress
READY_TIMEOUT = 120.0  # s for a restarted node's endpoints to appear (a loaded machine)
ANSWERS = ("termination", "subtask", "action")


# ---------------------------------------------------------------------------------------------- the check
class _Copies:
    """The copies of one (topic, episode, step), by the digest of their content: their CDR bytes cannot be
    compared (the alignment padding is whatever the publisher's memory held), so rosbags serializes the
    decoded message again."""
    __slots__ = ("digest", "segment", "times", "resent", "latched", "duplicated")

    def __init__(self, digest: bytes, segment: int, t: int):
        self.digest, self.segment, self.times = digest, segment, {t}
        self.resent = self.latched = self.duplicated = 0

    def add(self, digest: bytes, segment: int, t: int) -> None:
        if digest != self.digest or t in self.times:  # other content, or one receipt written twice
            self.duplicated += 1
        elif segment != self.segment:  # a later recorder's copy of a latched topic's history
            self.latched += 1
        else:  # published again: the env's re-send, or a controller's answer to a re-sent message
            self.resent += 1
        self.times.add(t)


def _fields(msg, topic: str):
    """What the check reads of a message (an observation's grid and image are not kept: 10,000 episodes)."""
    if topic == "observation":
        return SimpleNamespace(run_id=msg.run_id, done=msg.done, success=msg.success, reward=float(msg.reward),
                               episode_return=float(msg.episode_return))
    if topic == "instructions":
        return SimpleNamespace(run_id=msg.run_id)
    if topic == "episode_summary":
        return SimpleNamespace(steps=msg.steps, episode_return=float(msg.episode_return), success=msg.success,
                               aborted=msg.aborted, abort_reason=msg.abort_reason)
    return None


def read_bags(bags: list[Path]) -> tuple[dict, dict]:
    """rosbags: {episode: {topic: {step: (fields, _Copies)}}} of the round topics (summaries and lists under
    step 0) and per-topic message counts."""
    from rosbags.highlevel import AnyReader

    episodes: dict[int, dict] = defaultdict(lambda: defaultdict(dict))
    counts: Counter = Counter()
    for segment, bag in enumerate(bags):
        with AnyReader([bag]) as reader:
            for conn, t, raw in reader.messages():
                topic = conn.topic.rsplit("/", 1)[-1]
                counts[topic] += 1
                if topic not in ("observation", "instructions", "episode_summary") + ANSWERS:
                    continue
                msg = reader.deserialize(raw, conn.msgtype)
                digest = hashlib.blake2b(reader.typestore.serialize_cdr(msg, conn.msgtype), digest_size=16).digest()
                slot = episodes[int(msg.episode)][topic]
                step = getattr(msg, "step", 0)
                if step in slot:
                    slot[step][1].add(digest, segment, t)
                else:
                    slot[step] = (_fields(msg, topic), _Copies(digest, segment, t))
    return episodes, dict(counts)


def check_episode(topics: dict) -> tuple[str, list[str], Counter]:
    """(state, problems, copies) of one episode's recorded messages; state: complete, 'aborted: <reason>' or
    broken (problems say what); copies: resent, latched and duplicated counts."""
    problems = []
    copies = Counter()
    for slot in topics.values():
        for _, c in slot.values():
            copies.update(resent=c.resent, latched=c.latched, duplicated=c.duplicated)
    obs = topics.get("observation", {})
    summary = topics["episode_summary"][0][0] if topics.get("episode_summary") else None
    if not obs:
        return "broken", ["no observation"], copies
    last = max(obs)
    missing = [s for s in range(last + 1) if s not in obs]
    if missing:
        problems.append(f"observation steps missing: {missing[:5]}")
    if len({o.run_id for o, _ in obs.values()}) != 1:
        problems.append("observations of more than one env run")
    if any(obs[s][0].done for s in obs if s != last):
        problems.append("done before the last observation")
    aborted = summary is not None and summary.aborted
    answered_steps = range(last + (0 if aborted or obs[last][0].done else 1))
    for topic in ANSWERS:
        lacking = [s for s in answered_steps if s not in topics.get(topic, {})]
        if lacking:
            problems.append(f"{topic} missing at steps {lacking[:5]}")
    lists = topics.get("instructions", {})
    if not lists or lists[0][0].run_id != obs[min(obs)][0].run_id:
        problems.append("no instruction list of the episode's run")
    if summary is None:
        problems.append("no summary")
    else:
        final = obs[last][0]
        rewards = sum(float(obs[s][0].reward) for s in obs if s > 0)
        if summary.steps != last:
            problems.append(f"summary steps {summary.steps}, last observation {last}")
        if abs(summary.episode_return - final.episode_return) > 1e-4 or abs(summary.episode_return - rewards) > 1e-3:
            problems.append(f"summary return {summary.episode_return}, observations {final.episode_return} "
                            f"(rewards sum {rewards:.4f})")
        if aborted and not summary.abort_reason:
            problems.append("aborted without a reason")
        if not aborted and (not final.done or bool(summary.success) != bool(final.success)):
            problems.append(f"summary success {summary.success}, last observation done {final.done} "
                            f"success {final.success}")
    if problems:
        return "broken", problems, copies
    return (f"aborted: {summary.abort_reason}" if aborted else "complete"), [], copies


def check_bags(bags: list[Path], expected: int, spans: dict[int, tuple[float, float]],
               windows: list[dict]) -> dict:
    """The soak's figures: every episode 0..expected-1 (and any other recorded) checked, the broken ones
    put down to the kill whose window meets their span (`spans`: episode -> wall-clock (start, end)), else
    lost. `windows`: [{'node', 'start', 'end'}]."""
    episodes, counts = read_bags(bags)
    by_state: Counter = Counter()
    hit: Counter = Counter()
    lost, inconsistent, examples, hit_problems = [], [], {}, {}
    copies, steps = Counter(), 0
    for e in sorted(set(range(expected)) | set(episodes)):
        state, problems, c = check_episode(episodes[e]) if e in episodes else ("broken", ["not recorded"], Counter())
        copies.update(c)
        start, end = spans.get(e, (float("-inf"), float("inf")))
        killer = next((w["node"] for w in windows if start <= w["end"] and end >= w["start"]), None)
        if state != "broken":
            steps += max(episodes[e]["observation"])
            by_state["complete" if state == "complete" else "aborted"] += 1
            if state != "complete":
                hit[f"{state} (kill of {killer})" if killer else f"{state} (no kill)"] += 1
        elif killer:
            hit[f"killed: {killer}"] += 1
            hit_problems.setdefault(str(e), problems)
        else:
            lost.append(e)
            examples.setdefault(e, problems)
        if state.startswith("aborted") and not killer:
            inconsistent.append(e)
            examples.setdefault(e, [f"{state} outside every kill window"])
    return {"episodes": expected, "recorded_episodes": len(episodes), "complete": by_state["complete"],
            "aborted": by_state["aborted"], "steps": steps, "messages": sum(counts.values()),
            "messages_by_topic": counts, "hit_by_kills": dict(hit), "lost": len(lost),
            "lost_episodes": lost[:20], "aborted_without_kill": len(inconsistent),
            "duplicated": copies["duplicated"], "resent": copies["resent"], "latched_copies": copies["latched"],
            "problems": {str(e): p for e, p in list(examples.items())[:20]},
            "hit_problems": dict(list(hit_problems.items())[:20])}


def first_receipts(bag: Path) -> float:
    """Wall-clock s by which a restarted recorder had received each round topic once (inf: not all): its
    endpoints in the graph are not yet matched with every publisher, so a kill's window ends here."""
    from rosbags.highlevel import AnyReader

    first: dict[str, int] = {}
    with AnyReader([bag]) as reader:
        for conn, t, _ in reader.messages():
            first.setdefault(conn.topic.rsplit("/", 1)[-1], t)
            if all(topic in first for topic in ("observation",) + ANSWERS):
                return max(first[topic] for topic in ("observation",) + ANSWERS) / 1e9
    return float("inf")


# ---------------------------------------------------------------------------------------------- the run
def _endpoints(monitor: Monitor, topics: list[str], node_name: str) -> set[bytes]:
    """Gids of `node_name`'s publishers and subscriptions on `topics`, as the monitor's graph shows them."""
    node = monitor.node
    gids = set()
    for topic in topics:
        for info in node.get_publishers_info_by_topic(topic) + node.get_subscriptions_info_by_topic(topic):
            if info.node_name == node_name:
                gids.add(bytes(info.endpoint_gid))
    return gids


def _endpoint_topics(monitor: Monitor, node_name: str) -> list[str]:
    node = monitor.node
    return [t for t, _ in node.get_topic_names_and_types()
            if any(i.node_name == node_name for i in node.get_publishers_info_by_topic(t)
                   + node.get_subscriptions_info_by_topic(t))]


def _kill_schedule(args) -> list[tuple[int, str]]:
    """(summaries seen, node) of each kill, from the --kill-at fractions of the episodes."""
    return [(max(1, int(f * args.episodes)), name) for f, name in zip(args.kill_at, KILL_ORDER)]


def _argument_error(args, kills: list[tuple[int, str]]) -> str | None:
    if args.episodes < 1:
        return "--episodes must be at least 1"
    if len(args.kill_at) not in (0, len(KILL_ORDER)) or sorted(args.kill_at) != args.kill_at \
            or any(not 0 < f < 1 for f in args.kill_at):
        return (f"--kill-at takes {len(KILL_ORDER)} increasing fractions in (0, 1) (for "
                f"{', '.join(KILL_ORDER)}), or none")
    if len({k for k, _ in kills}) != len(kills) or any(k >= args.episodes - 1 for k, _ in kills):
        return "too few episodes for a kill at each of --kill-at"
    return None


def _node_params(args, first_segment: Path) -> dict[str, dict]:
    params = {
        # the env's first round waits for the recorder (observers) and for this monitor's summary subscription:
        # a monitor matched late gets the latched summaries all at once, after the kills were due
        "env": {"split": args.split, "seed": args.seed, "episodes": args.episodes, "observers": 1,
                "summary_subscribers": 2,
                "action_timeout": args.action_timeout, "image_rate": 0.0, "status_period": 0.0},
        "meta_controller": {"policy": "scripted", "observers": 1, "status_period": 0.0},
        "subtask_controller": {"policy": "expert", "observers": 1, "status_period": 0.0},
        "recorder": {"bag_path": str(first_segment)},
    }
    if args.num_instructions:
        params["env"]["num_instructions"] = args.num_instructions
    return params


def _run_with_kills(monitor: Monitor, procs: dict, params: dict, kills: list, windows: list[dict],
                    segments: list[Path], log_dir: Path, namespace: str, args, stop: StopSignals, start: float,
                    say) -> str | None:
    """Spin the monitor until the last episode's summary or a signal, killing and restarting a node at each
    of `kills` (taken off the list as they are done; their windows appended to `windows`); returns why the run
    failed (None: it did not)."""
    next_report = time.time() + 30
    while args.episodes - 1 not in monitor.summaries and not stop:
        monitor.spin_once(0.05)
        # a kill waits for the last one's window to be over (with the next window's lead): windows that
        # overlap would share the episodes they hit (a fast machine: ~12 episodes/s, restarts of 2-4 s)
        settled = not windows or time.time() > windows[-1]["end"] + KILL_MARGIN + FLUSH_PERIOD
        if kills and len(monitor.summaries) >= kills[0][0] and settled:
            _, name = kills.pop(0)
            windows.append(_kill_and_restart(name, procs, params, monitor, segments, log_dir, namespace, args))
            say(f"{name} killed after {windows[-1]['after_summaries']} summaries, served again after "
                f"{windows[-1]['end'] - windows[-1]['killed_at']:.1f} s")
        dead = [p for p in procs.values() if not p.running()]
        if dead:
            return f"{dead[0].name} node exited with code {dead[0].popen.returncode}:\n{dead[0].tail()}"
        if args.timeout and time.time() - start > args.timeout:
            return f"timed out after {args.timeout:g} s with {len(monitor.summaries)} summaries"
        if time.time() > next_report:
            next_report += 30
            say(f"{len(monitor.summaries)}/{args.episodes} summaries, {time.time() - start:.0f} s")
    if kills and not stop:
        return (f"the run ended before the kill of {', '.join(n for _, n in kills)} (each waits for the "
                f"last one's window to be over): more --episodes")
    return None


def _episode_spans(received: dict[int, float], start: float, episodes: int) -> dict[int, tuple[float, float]]:
    """An episode runs from the previous summary (or the start) to its own; one without a summary never ends."""
    spans, previous_end = {}, start
    for e in range(episodes):
        spans[e] = (previous_end, received.get(e, float("inf")))
        previous_end = received.get(e, previous_end)
    return spans


def _check_recording(segments: list[Path], windows: list[dict], received: dict[int, float],
                     spans: dict[int, tuple[float, float]], episodes: int) -> dict:
    """Complete the killed recorders' bags, end their windows at the next bag's first receipts, and check
    every bag (check_bags)."""
    from hcrl_ros.bags import repair_bag

    for s in segments[:-1]:  # a killed recorder's bag: its readable messages as a complete bag
        repair_bag(s)
    recorder_kills = [w for w in windows if w["node"] == "recorder"]
    for w, later in zip(recorder_kills, segments[1:]):
        w["end"] = max(w["end"], first_receipts(later))
    # interrupted (or failed): the episodes up to the last summary are checked
    expected = episodes if episodes - 1 in received else max(received, default=-1) + 1
    return check_bags(segments, expected, spans, windows)


def _print_report(result: dict, figures: dict, run_seconds: float, log_dir: Path) -> None:
    print(f"episodes {figures['episodes']} (recorded {figures['recorded_episodes']}): complete "
          f"{figures['complete']}, aborted {figures['aborted']}, steps {figures['steps']}, messages "
          f"{figures['messages']}")
    print("hit by kills: " + (", ".join(f"{k} {v}" for k, v in sorted(figures["hit_by_kills"].items()))
                              or "none"))
    print(f"lost {figures['lost']}, duplicated {figures['duplicated']} (re-sent copies {figures['resent']}, "
          f"latched history copies in a later bag {figures['latched_copies']}), "
          f"aborted without a kill {figures['aborted_without_kill']}")
    print(f"wall-clock {run_seconds:.1f} s, {result['episodes_per_s']:.2f} episodes/s "
          f"(check {result['check_s']} s)")
    for w in result["kills"]:
        print(f"kill {w['node']}: at {w['killed_at']} s, served again at {w['end']} s")
    if figures["problems"]:
        print("problems: " + json.dumps(figures["problems"]))
    print(f"bags: {', '.join(result['bags'])}; logs: {log_dir}")


def main(args) -> int:
    kills = _kill_schedule(args)
    error = _argument_error(args, kills)
    if error:
        print(f"hcrl soak: {error}", file=sys.stderr)
        return 2
    namespace = "/" + args.namespace.strip("/")
    log_dir = make_log_dir(args.log_dir, "hcrl-soak-")
    bag_root = Path(args.bag).resolve() if args.bag else log_dir / "bags"
    if holds_files(bag_root):
        print(f"hcrl soak: bag directory {bag_root} exists and is not empty", file=sys.stderr)
        return 2
    bag_root.mkdir(parents=True, exist_ok=True)
    segments = [bag_root / "segment_0"]

    def say(text: str) -> None:
        if not args.json or args.progress:
            print(f"hcrl soak: {text}", file=sys.stderr, flush=True)

    stop = StopSignals().install()
    keep_discovery_local()
    monitor = Monitor(namespace)
    params = _node_params(args, segments[0])
    procs: dict[str, NodeProcess] = {}
    windows: list[dict] = []
    failure = None
    start = time.time()
    try:
        for name in ("recorder", "meta_controller", "subtask_controller", "env"):
            procs[name] = NodeProcess(name, node_command(MODULES[name], namespace, params[name]), log_dir)
        say(f"{args.episodes} episodes in {namespace}, kills at episodes "
            f"{', '.join(f'{k} ({n})' for k, n in kills) or 'none'}; bags in {bag_root}, logs in {log_dir}")
        failure = _run_with_kills(monitor, procs, params, kills, windows, segments, log_dir, namespace, args, stop,
                                  start, say)
    except RuntimeError as err:  # a restarted node never came back, or the env had nothing left to run
        failure = str(err)
    finally:
        # the end is a window too: the episode in flight when a run is cut short is aborted ("shutdown")
        windows.append({"node": "stop", "killed_at": time.time(), "start": time.time(), "end": float("inf")})
        codes = stop_system(list(procs.values()), STOP_TIMEOUT)
        monitor.drain()
        received = dict(monitor.received_at)
        monitor.close()
        stop.restore()
    run_seconds = time.time() - start

    spans = _episode_spans(received, start, args.episodes)
    check_start = time.time()
    repaired = [str(s) for s in segments[:-1]]
    figures = _check_recording(segments, windows, received, spans, args.episodes)
    restarted_env = next((w for w in windows if w["node"] == "env"), None)
    served_after_env_restart = sum(1 for e in received if restarted_env and e >= restarted_env["first_episode"])
    result = {**figures, "summaries": len(received), "wall_clock_s": round(run_seconds, 1),
              "episodes_per_s": round(len(received) / run_seconds, 2), "check_s": round(time.time() - check_start, 1),
              "kills": [{k: (round(v - start, 2) if k in ("start", "end", "killed_at") else v)
                         for k, v in w.items()} for w in windows[:-1]],
              "served_after_env_restart": served_after_env_restart, "bags": [str(s) for s in segments],
              "repaired": repaired, "log_dir": str(log_dir), "exit_codes": codes, "error": failure}
    ok = (failure is None and not stop and not figures["lost"] and not figures["duplicated"]
          and not figures["aborted_without_kill"] and (restarted_env is None or served_after_env_restart > 0))
    if args.json:
        print(json.dumps(result))
    else:
        _print_report(result, figures, run_seconds, log_dir)
    if failure:
        print(f"hcrl soak: {failure}", file=sys.stderr)
    if stop:
        return 130
    return 0 if ok else 1


def _kill_and_restart(name: str, procs: dict, params: dict, monitor: Monitor, segments: list[Path],
                      log_dir: Path, namespace: str, args) -> dict:
    """SIGKILL `name` a moment into an episode, start it again, wait until all its endpoints are back in the
    graph: the kill's window (see the module doc)."""
    topics = _endpoint_topics(monitor, name)
    old = _endpoints(monitor, topics, name)
    wait_until = time.monotonic() + KILL_DELAY
    while time.monotonic() < wait_until:
        monitor.spin_once(0.01)
    killed_at = time.time()
    proc = procs[name]
    proc.signal(signal.SIGKILL)
    proc.wait(30)
    proc.close()
    window = {"node": name, "killed_at": killed_at, "after_summaries": len(monitor.summaries),
              "start": killed_at - KILL_MARGIN - (FLUSH_PERIOD if name == "recorder" else 0.0)}
    restart = dict(params[name])
    if name == "env":  # numbering goes on after the episodes it started (the one in flight included)
        monitor.drain(0.5)
        first = max(monitor.summaries, default=-1) + 2
        if first >= args.episodes:  # 0 would mean no limit
            raise RuntimeError(f"the env had started all {args.episodes} episodes before its kill: nothing "
                               f"left for a restarted one (more --episodes, or an earlier --kill-at)")
        restart.update(first_episode=first, episodes=args.episodes - first, seed=args.seed + first)
        window["first_episode"] = first
    if name == "recorder":
        segments.append(segments[0].parent / f"segment_{len(segments)}")
        restart["bag_path"] = str(segments[-1])
    procs[name] = NodeProcess(name, node_command(MODULES[name], namespace, restart), log_dir,
                              log_name=f"{name}-restarted")
    deadline = time.monotonic() + READY_TIMEOUT
    while True:
        fresh = _endpoints(monitor, topics, name) - old
        if len(fresh) >= len(old):
            break
        if time.monotonic() > deadline or not procs[name].running():
            raise RuntimeError(f"restarted {name} not in the graph after {READY_TIMEOUT:g} s:\n{procs[name].tail()}")
        monitor.spin_once(0.1)
    window["end"] = time.time()
    return window


def add_arguments(parser) -> None:
    parser.add_argument("--episodes", type=int, default=10000, help="episodes to run (default 10000)")
    parser.add_argument("--kill-at", type=float, nargs="*", default=[0.2, 0.4, 0.6, 0.8], metavar="F",
                        help="fractions of the episodes at which the env, the meta controller, the subtask "
                             "controller and the recorder are killed and restarted, one each (default 0.2 0.4 "
                             "0.6 0.8; none: no kills)")
    parser.add_argument("--split", default="train", help="task split (default train)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--num-instructions", type=int, default=0, metavar="K",
                        help="list length (default: the split's maximum)")
    parser.add_argument("--action-timeout", type=float, default=3.0,
                        help="env aborts an episode when no action comes within this many s (default 3)")
    parser.add_argument("--bag", default=None, metavar="DIR",
                        help="directory of the bags, one per recorder run (default: bags/ in the log directory)")
    parser.add_argument("--namespace", default="/hcrl", help="ROS namespace of the nodes (default /hcrl)")
    parser.add_argument("--timeout", type=float, default=0.0,
                        help="give up after this many seconds (default 0: never)")
    parser.add_argument("--log-dir", default=None, help="node logs (default: a new temporary directory)")
    parser.add_argument("--json", action="store_true", help="print one JSON object (progress: see --progress)")
    parser.add_argument("--progress", action="store_true", help="with --json: still print progress on stderr")
