"""The nodes as processes: start-up errors, a controller that dies and comes back, `hcrl run` end to end and
under SIGINT. Every process is started through the `process` fixture (own process group, SIGINT then
SIGKILL at teardown); ROS traffic stays on the session's private domain (conftest.py).
"""
from __future__ import annotations

from functools import partial

import json
import os
import signal
import subprocess
import sys


import hcrl_msgs.msg as M
from hcrl_ros.ros.qos import EPISODE_SUMMARY_TOPIC, SUMMARY_QOS
from hcrl_ros.ros.qos import spin_until as qos_spin_until


def _ros_args(ns, **params):
    args = ["--ros-args", "-r", f"__ns:={ns}"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    return args


def _node(process, module, ns, **params):
    return process.python("-m", f"hcrl_ros.ros.{module}", *_ros_args(ns, **params), name=module)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def test_bad_parameters_exit_with_a_clear_message(process):
    env = _node(process, "env_node", "/hcrl_bad", instructions='"Visit cow; Jump over moon"')
    assert env.wait(30) == 2
    assert "error: env: bad parameters: instruction 'Jump over moon': unknown verb 'jump'" in env.output()
    meta = _node(process, "meta_controller_node", "/hcrl_bad", policy="nope")
    assert meta.wait(30) == 2
    assert "error: parameter policy: 'nope' is not allowed: must be one of: learned, scripted" in meta.output()


def test_killed_meta_controller_aborts_the_episode_and_a_restarted_one_runs_the_next(process, ros_context, make_node):
    from rclpy.executors import SingleThreadedExecutor

    ns = "/hcrl_kill"
    node = make_node("watch", namespace=ns)
    summaries = []
    node.create_subscription(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, summaries.append, SUMMARY_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)

    spin_until = partial(qos_spin_until, ex)

    _node(process, "env_node", ns, action_timeout=1.0, status_period=0.0)
    _node(process, "subtask_controller_node", ns, status_period=0.0)
    meta = _node(process, "meta_controller_node", ns, status_period=0.0)
    assert spin_until(lambda: len(summaries) >= 2, 60), "no episodes ran"
    assert not any(s.aborted for s in summaries)
    meta.popen.send_signal(signal.SIGKILL)  # dies mid-episode (episodes follow each other without a gap)
    meta.wait(10)
    assert spin_until(lambda: any(s.aborted for s in summaries), 20), "the env did not abort the episode"
    aborted = next(s for s in summaries if s.aborted)
    assert "no action for episode" in aborted.abort_reason and "action_timeout=1" in aborted.abort_reason
    restarted = _node(process, "meta_controller_node", ns, status_period=0.0)
    assert spin_until(lambda: any(not s.aborted and s.episode > aborted.episode for s in summaries), 40), \
        f"no clean episode after the restart:\n{restarted.output()[-2000:]}"
    clean = next(s for s in summaries if not s.aborted and s.episode > aborted.episode)
    assert clean.steps > 0 and clean.instructions_completed > 0
    numbers = [s.episode for s in summaries]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    ex.shutdown()


def test_hcrl_run_prints_results_and_sigint_stops_every_process(process, tmp_path):
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--episodes", "2", "--namespace", "/hcrl_run1",
                   "--log-dir", str(tmp_path / "logs1")], name="hcrl-run")
    assert run.wait(90) == 0, run.output()
    out = run.output()
    assert "episode 0: return" in out and "episode 1: return" in out
    assert "episode   return success steps instructions aborted" in out and "bag: none" in out
    for name in ("env", "meta_controller", "subtask_controller"):
        log = (tmp_path / "logs1" / f"{name}.log").read_text()
        assert "final stats" in log, f"{name} did not stop cleanly:\n{log[-2000:]}"

    # SIGINT while it runs (1000 episodes would take minutes): everything ends, cleanly, and the recorder
    # (when the recorder node is there) finishes its bag
    recorder = _have("hcrl_ros.ros.recorder_node") and _have("hcrl_ros.bags")
    bag = tmp_path / "bag"
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--episodes", "1000", "--json", "--progress",
                   "--namespace", "/hcrl_run2", "--log-dir", str(tmp_path / "logs2"),
                   *(["--bag", str(bag)] if recorder else [])], name="hcrl-run-sigint")
    run.wait_for_output(r"episode 1: return", timeout=60)
    pids = {name: int(pid) for name, pid in
            (part.split() for part in run.wait_for_output(r"pids: ([^)]*)").group(1).split(", "))}
    nodes = {"env", "meta_controller", "subtask_controller"} | ({"recorder"} if recorder else set())
    assert set(pids) == nodes
    os.kill(run.pid, signal.SIGINT)  # to hcrl run alone, as a user's Ctrl-C would be handled by it
    assert run.wait(40) == 130
    result = json.loads(next(line for line in run.output().splitlines() if line.startswith("{")))
    assert result["interrupted"] and result["completed_episodes"] >= 2
    assert result["exit_codes"] == {name: 0 for name in nodes}
    assert not [name for name, pid in pids.items() if _alive(pid)]
    if recorder:
        assert result["bag"] == str(bag)
        info = subprocess.run([sys.executable, "-m", "hcrl_ros.cli", "bag", "info", str(bag), "--json"],
                              capture_output=True, text=True, timeout=60)
        info = json.loads(info.stdout)
        counts = {t["name"].rsplit("/", 1)[-1]: t["message_count"] for t in info["topics"]}
        assert info["complete"] and info["namespace"] == "/hcrl_run2"
        assert counts["episode_summary"] >= result["completed_episodes"]
        # every round is in the bag, counted by key (re-sent answers to a re-sent observation are copies): each
        # finished episode complete; the one the SIGINT cut may lack the last round's later messages
        from hcrl_ros.bags import iter_episodes
        read = list(iter_episodes(bag))
        episodes = [e for e in read if e.observations]
        finished = [e for e in episodes if e.summary is not None and not e.summary.aborted]
        assert len(finished) >= 2 and all(e.complete for e in finished), [(e.episode, e.complete) for e in finished]
        # the results count the episode the SIGINT cut (aborted, reason "shutdown"): the bag has each of them
        by_episode = {e.episode: e for e in read}
        for e in result["episodes"]:
            summary = by_episode[e["episode"]].summary
            assert summary is not None and (summary.aborted, summary.steps) == (e["aborted"], e["steps"]), e
        assert len(finished) == result["completed_episodes"] - result["aborted_episodes"]
        for e in episodes:
            rounds = [len(set(e.terminations)), len(set(e.subtasks)), len(set(e.actions))]
            assert max(rounds) - min(rounds) <= 1, (e.episode, rounds)


def _have(module: str) -> bool:
    from importlib.util import find_spec

    return find_spec(module) is not None


def test_hcrl_run_learned_runs_the_shipped_models_through_the_nodes(process, tmp_path):
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--learned", "--episodes", "1", "--split",
                   "train", "--json", "--namespace", "/hcrl_learned", "--log-dir", str(tmp_path / "logs")],
                  name="hcrl-run-learned")
    assert run.wait(120) == 0, run.output()
    result = json.loads(next(line for line in run.output().splitlines() if line.startswith("{")))
    assert result["completed_episodes"] == 1 and result["aborted_episodes"] == 0
    for name in ("meta_controller", "subtask_controller"):
        log = (tmp_path / "logs" / f"{name}.log").read_text()
        assert "ready: policy=learned" in log, log[-2000:]
