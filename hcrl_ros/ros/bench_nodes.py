"""`hcrl bench nodes`: lock-step rounds/s through the three nodes, recorder on and off, with the expert
policies (scripted Near-Optimal meta controller, subtask expert) and with the shipped learned agent
(`--agents`), each beside an in-process baseline (the same world and policies in one loop, no ROS) measured
in the same run; the ratio of the two is the nodes' cost (the goals: >= 0.85, and >= 1,000 rounds/s with
the experts).

Each configuration starts the env, meta controller and subtask controller (and the recorder) as processes,
as `hcrl run` does, with the env on a fixed instruction-list-free train split; this process listens to the
episode summaries. Rounds/s = the rounds of the episodes that finished between the first summary and the
last, over the time between those two summaries' stamps (the env's clock), so start-up and discovery are
left out and episode boundaries (terminal observation, summary, next instruction list) are in. At shutdown
each node logs its statistics ('final stats {json}'): the age of every message it received (header stamp
to callback: the hop's latency, publish + DDS + executor + deserialisation), and its compute per callback
(env: world step and the whole round; meta: decide; subtask: termination, action), and the process's CPU
time per round (all its threads: Python, rclpy, Fast DDS). They are reported as where the time of a round
goes. Two same-run baselines: `in_process_rate` (the same world and expert calls in one loop, no ROS: the
compute floor) and `ping_pong` (an Observation to another process and an Action back: one hop's latency
with an idle receiver).

Both controllers work ahead by default (`compute_ahead` on the subtask controller: the action for the
subtask in force while the meta decides; `decide_early` on the meta controller: its decision as soon as the
observation arrives, for policies that ignore the termination, and publishes it without waiting for the
termination); `measure_nodes(ahead=False)` turns both off. A learned subtask controller samples, so ahead
it computes only its forward pass (`prepare`).

`reference_episodes` (also used by test/test_ros_faithful.py): the same episodes in-process, with the
world owner's ExpertAgent.
"""
from __future__ import annotations

import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

GOAL_ROUNDS_PER_S = 1000  # rounds/s through the nodes, with the experts
GOAL_RATIO = 0.85          # of the in-process rate, with the experts and with the learned agent
GOAL_BATCH_RATIO = 30      # environment steps/s at batch 64 over batch 1, in one run
AGENTS = ("experts", "learned")


def policy_parameters(agent: str) -> tuple[dict, dict]:
    """(meta controller, subtask controller) node parameters of an agent: the experts or the shipped models."""
    if agent == "experts":
        return {"policy": "scripted"}, {"policy": "expert"}
    from hcrl_ros.ros.run import LEARNED_META_CHECKPOINT, LEARNED_SUBTASK_CHECKPOINT
    return ({"policy": "learned", "checkpoint": LEARNED_META_CHECKPOINT},
            {"policy": "learned", "checkpoint": LEARNED_SUBTASK_CHECKPOINT})


def reference_episodes(episodes: int, *, split: str = "train", seed: int = 0, enemy_aware: bool = True,
                       instructions: str = "", num_instructions: int = 0, max_steps: int = 0,
                       forgiving: bool = False, batch: int = 1) -> list[dict]:
    """The first `episodes` episodes of BatchedWorld(batch, the env node's config, seed) played in-process by
    ExpertAgent (Near-Optimal, or Shortest-Path without enemy_aware), numbered as the env node numbers them
    (a row's next episode gets the next number, rows in order; once all have started, a row that finishes
    idles on no-ops, as the env node's does): actions, rewards, return, success, in episode order."""
    from hcrl_ros.ros.worlds import world_config
    from hcrl_ros.world.experts import ExpertAgent
    from hcrl_ros.world.world import BatchedWorld

    config = world_config(split, instructions, num_instructions, max_steps, forgiving)
    world = BatchedWorld(batch, config, seed)
    world.reset()
    agent = ExpertAgent("near-optimal" if enemy_aware else "shortest-path")
    rows = list(range(min(batch, episodes))) + [-1] * max(0, batch - episodes)  # row -> episode (-1: idle)
    started = len([e for e in rows if e >= 0])
    steps = {e: ([], []) for e in rows if e >= 0}
    out: dict[int, dict] = {}
    while len(out) < episodes:
        a = agent.act(world)
        a[np.array(rows) < 0] = 0
        _, reward, done, info = world.step(a)
        for i, e in enumerate(rows):
            if e < 0:
                continue
            steps[e][0].append(int(a[i]))
            steps[e][1].append(float(reward[i]))
            if done[i]:
                out[e] = {"actions": steps[e][0], "rewards": steps[e][1], "steps": int(info.steps[i]),
                          "episode_return": float(info.episode_return[i]), "success": bool(info.success[i]),
                          "instructions_completed": int(info.instructions_completed[i])}
                rows[i] = started if started < episodes else -1
                if rows[i] >= 0:
                    steps[started], started = ([], []), started + 1
    return [out[e] for e in range(episodes)]


def in_process_rate(rounds: int, seed: int = 0, agent: str = "experts") -> dict:
    """Rounds/s of the same work in one process without ROS: the agent's meta and subtask policies
    (termination and action) + world step, on batch-size-1 arrays, as the nodes compute them."""
    from hcrl_ros.protocol import ObservationInfo, TerminationInfo

    world, meta, sub = _in_process_parts(1, seed, agent)
    times = {"world_step": 0.0, "decide": 0.0, "termination": 0.0, "action": 0.0}
    prev, prev_action, subtask = None, None, None
    lst = None
    n = 0
    start = time.perf_counter()
    while n < rounds:
        if lst is None:
            lst = _instruction_list(world, 0)
            first = True
            prev, prev_action, subtask = None, -1, None
        obs = world.obs[0].copy()
        info = ObservationInfo(0, int(world.steps[0]), 10, 0, 0, 0.0, 0.0, False, False, int(world.current_instruction[0]),
                               len(lst), int(world.current_instruction[0]), "")
        t0 = time.perf_counter()
        p, term = 0.0, False
        if subtask:
            p, term = (x[0] for x in sub.termination([prev], [obs], np.array([prev_action]), *_one(subtask)))
        t1 = time.perf_counter()
        d, = meta.decide([0], [obs], [info], [lst], [TerminationInfo(0, info.step, None, None, p, term)],
                         np.array([first]))
        first = False
        t2 = time.perf_counter()
        subtask = (d.verb, d.target)
        action = int(sub.act([obs if prev is None else prev], [obs], *_one(subtask))[0][0])
        t3 = time.perf_counter()
        _, _, done, _ = world.step(np.array([action]))
        t4 = time.perf_counter()
        times["termination"] += t1 - t0
        times["decide"] += t2 - t1
        times["action"] += t3 - t2
        times["world_step"] += t4 - t3
        prev, prev_action = obs, action
        n += 1
        if done[0]:
            lst = None
    elapsed = time.perf_counter() - start
    return {"rounds": n, "rounds_per_s": round(n / elapsed, 1),
            "compute_us": {k: round(1e6 * v / n, 1) for k, v in times.items()}}


def _in_process_parts(batch: int, seed: int, agent: str):
    """(world, meta policy, subtask policy) as the env and controller nodes make them."""
    from hcrl_ros.rounds.policies import make_meta_policy, make_subtask_policy
    from hcrl_ros.ros.worlds import world_config
    from hcrl_ros.world.world import BatchedWorld

    world = BatchedWorld(batch, world_config("train"), seed)
    world.reset()
    meta_params, sub_params = policy_parameters(agent)
    return (world, make_meta_policy(meta_params.pop("policy"), meta_params),
            make_subtask_policy(sub_params.pop("policy"), sub_params))


def _instruction_list(world, row: int):
    from hcrl_ros.protocol import InstructionList

    il = world.instruction_list(row)
    return InstructionList(row, "train", np.array([i.kind for i in il]), np.array([i.obj for i in il]),
                           tuple(i.text for i in il), world.max_steps)


def _one(subtask) -> tuple[np.ndarray, np.ndarray]:
    """verb, target [1] of one subtask."""
    return np.array([subtask[0]]), np.array([subtask[1]])


def in_process_batch_rate(batch: int, rounds: int, seed: int = 0, agent: str = "experts") -> dict:
    """Environment steps/s of a batched round's work in one process without ROS: the batch policies
    (termination, decide, act) + the world's step at `batch` rows, as the nodes call them.
    The compute floor of `hcrl bench nodes --batch-sizes`: no transport makes the nodes faster than this."""
    from hcrl_ros.protocol import ObservationInfo, TerminationInfo

    world, meta, sub = _in_process_parts(batch, seed, agent)
    rows = range(batch)
    lists = [_instruction_list(world, i) for i in rows]
    new = np.ones(batch, dtype=bool)
    prev_obs, prev_action = world.obs.copy(), np.full(batch, -1)
    verb, target = np.full(batch, -1), np.full(batch, -1)
    times = {"world_step": 0.0, "decide": 0.0, "termination": 0.0, "action": 0.0}
    episodes = successes = 0
    start = time.perf_counter()
    for _ in range(rounds):
        obs = world.obs.copy()
        t0 = time.perf_counter()
        probability, terminated = sub.termination(list(prev_obs), list(obs), prev_action, verb, target)
        t1 = time.perf_counter()
        infos = [ObservationInfo(i, int(world.steps[i]), 10, 0, 0, 0.0, 0.0, False, False,
                                 int(world.current_instruction[i]), len(lists[i]), int(world.current_instruction[i]),
                                 "") for i in rows]
        terminations = [TerminationInfo(i, infos[i].step, None, None, float(probability[i]), bool(terminated[i]))
                        for i in rows]
        decisions = meta.decide(list(rows), list(obs), infos, lists, terminations, new)
        verb = np.array([d.verb for d in decisions])
        target = np.array([d.target for d in decisions])
        t2 = time.perf_counter()
        action = sub.act(list(prev_obs), list(obs), verb, target)[0]
        t3 = time.perf_counter()
        _, _, done, info = world.step(np.asarray(action))
        t4 = time.perf_counter()
        episodes, successes = episodes + int(done.sum()), successes + int(info.success[done].sum())
        for key, dt in zip(times, (t4 - t3, t2 - t1, t1 - t0, t3 - t2)):
            times[key] += dt
        prev_obs, prev_action, new = obs, np.asarray(action).copy(), done.copy()
        for i in np.flatnonzero(done):  # the row shows its next episode: no previous step, no subtask in force
            lists[i], prev_obs[i] = _instruction_list(world, i), world.obs[i]
            prev_action[i] = verb[i] = target[i] = -1
    elapsed = time.perf_counter() - start
    return {"batch": batch, "rounds": rounds, "steps_per_s": round(rounds * batch / elapsed, 1),
            "episodes": episodes, "successes": successes,
            "compute_us": {k: round(1e6 * v / rounds, 1) for k, v in times.items()}}


def _final_stats(log: Path) -> dict | None:
    match = None
    for match in re.finditer(r"final stats (\{.*\})", log.read_text(errors="replace")):
        pass
    return json.loads(match.group(1)) if match else None


def measure_nodes(rounds: int, recorder: bool, seed: int = 0, namespace: str = "/hcrl_bench",
                  timeout: float = 300.0, ahead: bool = True, agent: str = "experts", batch: int = 1) -> dict:
    """Run the nodes for about `rounds` environment steps (whole episodes) and measure steps/s: at batch 1 the
    rounds/s; at batch B > 1 (the env's batched rounds) B episodes a round, the steps of the episodes that
    finished between the first summary and the last over that time (in a steady state the steps of the
    episodes in flight at the start, counted, and at the end, not counted, even out)."""
    from hcrl_ros.ros.convert import stamp_seconds
    from hcrl_ros.ros.run import Monitor, NodeProcess, STOP_TIMEOUT, node_command, stop_system

    log_dir = Path(tempfile.mkdtemp(prefix="hcrl-bench-nodes-"))
    bag = log_dir / "bag" if recorder else None
    observers = 1 if recorder else 0
    monitor = Monitor(namespace)
    specs = [("recorder", "recorder_node", {"bag_path": str(bag), "status_period": 0.0})] if recorder else []
    meta_params, sub_params = policy_parameters(agent)
    specs += [("meta_controller", "meta_controller_node", {"observers": observers, "status_period": 0.0,
                                                            "decide_early": ahead, "max_batch": batch,
                                                            **meta_params}),
              ("subtask_controller", "subtask_controller_node", {"observers": observers, "status_period": 0.0,
                                                                 "compute_ahead": ahead, **sub_params}),
              ("env", "env_node", {"seed": seed, "observers": observers, "status_period": 0.0, "batch": batch,
                                   "image_rate": 0.0})]  # the rounds, not the recorder's view/image
    procs = [NodeProcess(name, node_command(module, namespace, params), log_dir) for name, module, params in specs]
    error = None
    start = time.monotonic()
    try:
        while True:
            monitor.spin_once(0.05)
            done = [monitor.summaries[e] for e in monitor.order]
            if len(done) >= 2 and sum(int(m.steps) for m in done[1:]) >= rounds:
                break
            dead = [p for p in procs if not p.running()]
            if dead:
                error = f"{dead[0].name} exited with {dead[0].popen.returncode}: {dead[0].tail()}"
                break
            if time.monotonic() - start > timeout:
                error = f"timed out after {timeout} s"
                break
    finally:
        stop_system(procs, STOP_TIMEOUT)
        monitor.close()
    done = [monitor.summaries[e] for e in monitor.order]
    result = {"agent": agent, "recorder": recorder, "ahead": ahead, "batch": batch, "error": error,
              "log_dir": str(log_dir)}
    if len(done) >= 2:
        dt = stamp_seconds(done[-1].header.stamp) - stamp_seconds(done[0].header.stamp)
        n = sum(int(m.steps) for m in done[1:])
        result.update(rounds=n, episodes=len(done) - 1, seconds=round(dt, 3),
                      rounds_per_s=round(n / dt, 1) if dt > 0 else None,
                      aborted=sum(bool(m.aborted) for m in done))
    stats = {p.name: _final_stats(p.log_path) for p in procs}
    result["stats"] = stats
    cpu = {name: (st or {}).get("cpu_us_per_round") for name, st in stats.items()}
    result["cpu_us_per_round"] = {k: v for k, v in cpu.items() if v is not None} or None
    result["breakdown_us"] = breakdown(stats)
    return result


def breakdown(stats: dict) -> dict:
    """Mean microseconds of each part of a round, on its critical path, from the nodes' final stats."""
    def get(node, section, key):
        s = (stats.get(node) or {}).get(section, {}).get(key) or {}
        return s.get("mean_us")

    parts = {
        "hop observation -> subtask controller": get("subtask_controller", "hop_latency", "observation"),
        "hop observation -> meta": get("meta_controller", "hop_latency", "observation"),
        "subtask controller: termination": get("subtask_controller", "compute", "termination"),
        "hop termination -> meta (not waited for when the meta decides early)": get(
            "meta_controller", "hop_latency", "termination"),
        "meta: decide": get("meta_controller", "compute", "decide"),
        "hop subtask -> subtask controller": get("subtask_controller", "hop_latency", "subtask"),
        "subtask controller: action (when not computed ahead)": get("subtask_controller", "compute", "action"),
        "subtask controller: action computed ahead (overlaps the meta)": get("subtask_controller", "compute",
                                                                             "action_ahead"),
        "hop action -> env": get("env", "hop_latency", "action"),
        "env: world step": get("env", "compute", "world_step"),
    }
    parts["round (env: observation published -> action received)"] = get("env", "compute", "round")
    ahead = (stats.get("subtask_controller") or {}).get("action_ahead") or {}
    parts["actions computed ahead (hits / rounds)"] = (
        f"{ahead.get('hits')}/{(stats.get('subtask_controller') or {}).get('rounds')}" if ahead else None)
    return parts


def _pong_main(namespace: str) -> int:
    """Child of `ping_pong`: answer every `bench_ping` Observation with a `bench_pong` Action."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node

    import hcrl_msgs.msg as M
    from hcrl_ros.ros.qos import ROUND_QOS

    rclpy.init()
    node = Node("bench_pong", namespace=namespace)
    pub = node.create_publisher(M.Action, "bench_pong", ROUND_QOS)
    reply = M.Action()

    def on_ping(msg):
        reply.episode, reply.step = msg.episode, msg.step
        pub.publish(reply)

    node.create_subscription(M.Observation, "bench_ping", on_ping, ROUND_QOS)
    executor = EventsExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, Exception):
        pass
    rclpy.try_shutdown()
    return 0


def ping_pong(count: int = 500, namespace: str = "/hcrl_bench_pp") -> dict:
    """Same-run baseline for one hop: round trips of an Observation-sized message to another process and
    an Action back, both sides on EventsExecutor as the nodes are. One hop ~ half the round trip."""
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    import hcrl_msgs.msg as M
    from hcrl_ros import protocol as P
    from hcrl_ros.ros import convert as C
    from hcrl_ros.ros.qos import ROUND_QOS, wait_for_publishers, wait_for_subscribers
    from hcrl_ros.ros.run import NodeProcess, stop_processes
    from hcrl_ros.world.world import BatchedWorld, WorldConfig

    log_dir = Path(tempfile.mkdtemp(prefix="hcrl-bench-pp-"))
    proc = NodeProcess("pong", [sys.executable, "-u", "-m", "hcrl_ros.ros.bench_nodes", "--pong", namespace],
                       log_dir)
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = Node("bench_ping", namespace=namespace, context=context)
    got = []
    pub = node.create_publisher(M.Observation, "bench_ping", ROUND_QOS)
    sub = node.create_subscription(M.Action, "bench_pong", lambda m: got.append(m.step), ROUND_QOS)
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    rtts = []
    try:
        if not (wait_for_subscribers(pub, 1, 30) and wait_for_publishers(sub, 1, 30)):
            return {"error": "pong did not match"}
        world = BatchedWorld(1, WorldConfig(), 0)
        world.reset()
        msg = C.observation_msg(world.obs[0], P.ObservationInfo(0, 0, 10, 0, 0, 0.0, 0.0, False, False, 0, 4, 0,
                                                                "Visit cow"))
        for i in range(count + 50):
            msg.step = i
            t0 = time.perf_counter()
            pub.publish(msg)
            deadline = t0 + 2.0
            while not got or got[-1] != i:
                executor.spin_once(timeout_sec=0.01)
                if time.perf_counter() > deadline:
                    break
            if i >= 50:  # warm-up
                rtts.append(time.perf_counter() - t0)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        stop_processes([proc], 5.0)
    rtts = np.array(rtts) * 1e6
    return {"round_trips": len(rtts), "rtt_median_us": round(float(np.median(rtts)), 1),
            "rtt_p90_us": round(float(np.percentile(rtts, 90)), 1),
            "hop_us": round(float(np.median(rtts)) / 2, 1)}


def bench_batches(batches: list[int], agents: list[str], rounds: int, recorder: bool, json_out: bool) -> dict:
    """`hcrl bench nodes --batch-sizes 1,64`: environment steps/s through the nodes at each batch size, one after the
    other in this run, for each agent, and the ratio of the largest batch's to batch 1's (the goal: >= 30 x).
    Beside it, what bounds that ratio in the same run: the largest batch's rounds in one process without ROS
    (`in_process_batch_rate`) plus three one-way hops (`ping_pong`) a round."""
    load_before = os.getloadavg()[0]
    agent_rounds = {"experts": rounds, "learned": max(200, rounds // 5)}
    largest = max(batches)
    # the compute floor of the largest batch, and one hop's latency: what bounds its rate through the nodes
    in_process = {agent: in_process_batch_rate(largest, max(10, agent_rounds[agent] // 20), agent=agent)
                  for agent in agents}
    hop = ping_pong()
    # B episodes a round make a round longer but far fewer of them: about as long a run for every batch size
    results = [measure_nodes(agent_rounds[agent] * min(b, 16), recorder, agent=agent, batch=b,
                             namespace=f"/hcrl_bench_b{b}") for agent in agents for b in batches]
    out = {"benchmark": "nodes_batch", "goal_ratio": GOAL_BATCH_RATIO, "batches": batches, "cpus": os.cpu_count(),
           "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],
           "in_process": in_process, "ping_pong": hop,
           "results": [{k: v for k, v in r.items() if k != "stats"} for r in results]}
    for agent in agents:
        rate = {r["batch"]: r.get("rounds_per_s") for r in out["results"] if r["agent"] == agent}
        if rate.get(1) and rate.get(largest):
            out.setdefault("ratio", {})[agent] = round(rate[largest] / rate[1], 1)
            # a round's compute, then its three hops (observations out, subtask arguments, actions back) one
            # after the other; a batch message's hop is at least the single Observation's
            round_s = largest / in_process[agent]["steps_per_s"] + 3 * hop.get("hop_us", 0.0) * 1e-6
            out.setdefault("ratio_bound", {})[agent] = round(largest / round_s / rate[1], 1)
    if not json_out:
        print(f"load average {out['load_average'][0]} -> {out['load_average'][1]} on {out['cpus']} CPUs")
        for r in out["results"]:
            label = f"{r['agent']}, batch {r['batch']}, recorder {'on' if r['recorder'] else 'off'}"
            if r.get("error"):
                print(f"{label}: ERROR {r['error']}")
                continue
            cpu = r.get("cpu_us_per_round") or {}
            print(f"{label}: {r.get('rounds_per_s') or 0:.0f} env steps/s over {r.get('rounds')} steps "
                  f"({r.get('episodes')} episodes, {r.get('aborted')} aborted); CPU per round (us): "
                  + ", ".join(f"{k} {v:.0f}" for k, v in cpu.items()))
        if "hop_us" in hop:
            print(f"ping-pong (Observation out, Action back, 2 processes): one hop ~{hop['hop_us']:.0f} us")
        for agent, ratio in out.get("ratio", {}).items():
            floor = in_process[agent]
            print(f"{agent}: in-process (no ROS) at batch {largest}: {floor['steps_per_s']:.0f} env steps/s; "
                  "compute per round (us): " + ", ".join(f"{k} {v:.0f}" for k, v in floor["compute_us"].items()))
            print(f"{agent}: batch {largest} / batch 1 = {ratio} x (goal >= {GOAL_BATCH_RATIO} x); that compute and "
                  f"3 hops per round bound it at {out['ratio_bound'][agent]} x")
    return out


def bench_nodes(args) -> dict:
    from importlib.util import find_spec

    rounds = int(getattr(args, "rounds", 2000) or 2000)
    mode = getattr(args, "recorder", "auto")
    agents = [a.strip() for a in str(getattr(args, "agents", None) or ",".join(AGENTS)).split(",")]
    unknown = [a for a in agents if a not in AGENTS]
    if unknown:
        raise SystemExit(f"hcrl bench nodes: unknown agent {unknown[0]!r} (known: {', '.join(AGENTS)})")
    have_recorder = find_spec("hcrl_ros.ros.recorder_node") is not None
    batches = getattr(args, "batch_sizes", None)
    if batches:
        try:
            sizes = [int(b) for b in str(batches).split(",")]
        except ValueError:
            raise SystemExit(f"hcrl bench nodes: --batch-sizes takes sizes like 1,64, not {batches!r}") from None
        if any(b < 1 for b in sizes) or 1 not in sizes:
            raise SystemExit(f"hcrl bench nodes: --batch-sizes must be >= 1 and include 1, got {batches!r}")
        return bench_batches(sizes, agents, rounds, mode == "on", getattr(args, "json", False))
    if mode == "auto":
        mode = "both" if have_recorder else "off"
    if mode in ("on", "both") and not have_recorder:
        raise SystemExit("hcrl bench nodes: the recorder node (hcrl_ros.ros.recorder_node) is not available")
    configs = {"off": [False], "on": [True], "both": [False, True]}[mode]
    load_before = os.getloadavg()[0]
    # the learned agent's rounds are ~10x the experts': fewer of them take as long
    agent_rounds = {"experts": rounds, "learned": max(200, rounds // 5)}
    baselines = {agent: in_process_rate(min(agent_rounds[agent], 1000), agent=agent) for agent in agents}
    hop = ping_pong()
    results = [measure_nodes(agent_rounds[agent], rec, agent=agent) for agent in agents for rec in configs]
    out = {
        "benchmark": "nodes",
        "goal_rounds_per_s": GOAL_ROUNDS_PER_S,
        "goal_ratio_to_in_process": GOAL_RATIO,
        "in_process": baselines,
        "ping_pong": hop,
        "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
        "results": [{k: v for k, v in r.items() if k != "stats"} for r in results],
        "node_stats": {f"{r['agent']}_recorder_{'on' if r['recorder'] else 'off'}": r["stats"] for r in results},
    }
    for r in out["results"]:
        if r.get("rounds_per_s"):
            r["ratio_to_in_process"] = round(r["rounds_per_s"] / baselines[r["agent"]]["rounds_per_s"], 3)
    if not getattr(args, "json", False):
        for agent, baseline in baselines.items():
            print(f"in-process (no ROS), {agent}: {baseline['rounds_per_s']:.0f} rounds/s; compute per round (us): "
                  + ", ".join(f"{k} {v}" for k, v in baseline["compute_us"].items()))
        if "hop_us" in hop:
            print(f"ping-pong (Observation out, Action back, 2 processes): round trip median "
                  f"{hop['rtt_median_us']:.0f} us (p90 {hop['rtt_p90_us']:.0f}): one hop ~{hop['hop_us']:.0f} us, so 3 hops/round (the "
                  f"experts' critical path) bound ~{1e6 / (3 * hop['hop_us']):.0f} rounds/s before any compute")
        print(f"load average {out['load_average'][0]} -> {out['load_average'][1]} on {out['cpus']} CPUs")
        for r in out["results"]:
            label = f"{r['agent']}, recorder {'on ' if r['recorder'] else 'off'}"
            if r.get("error"):
                print(f"{label}: ERROR {r['error']}")
                continue
            ratio = r.get("ratio_to_in_process")
            goals = f"goal >= {GOAL_RATIO} x"
            if r["agent"] == "experts":
                goals += f" and {GOAL_ROUNDS_PER_S} rounds/s"
            print(f"{label}: {r.get('rounds_per_s') or 0:.0f} rounds/s over {r.get('rounds')} rounds "
                  f"({r.get('episodes')} episodes, {r.get('aborted')} aborted); {ratio} x in-process; {goals}")
            if r.get("cpu_us_per_round"):
                cpu = r["cpu_us_per_round"]
                print("    CPU per round (us): " + ", ".join(f"{k} {v:.0f}" for k, v in cpu.items())
                      + f"; total {sum(cpu.values()):.0f} of {1e6 / r['rounds_per_s']:.0f} us wall per round")
            for part, us in r["breakdown_us"].items():
                unit = "" if isinstance(us, str) else " us"
                print(f"    {part:<70} {us if us is not None else '-':>8}{unit}")
    return out


def main(args) -> int:  # `python -m hcrl_ros.ros.bench_nodes [--rounds N] [--json]`
    result = bench_nodes(args)
    if getattr(args, "json", False):
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    import argparse

    if sys.argv[1:2] == ["--pong"]:
        sys.exit(_pong_main(sys.argv[2]))

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2000)
    parser.add_argument("--recorder", default="auto", choices=("auto", "on", "off", "both"))
    parser.add_argument("--agents", default=",".join(AGENTS))
    parser.add_argument("--batch-sizes", default=None)
    parser.add_argument("--json", action="store_true")
    sys.exit(main(parser.parse_args()))
