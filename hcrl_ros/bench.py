"""`hcrl bench TARGET`: throughput benchmarks, each reporting ratios against a baseline run in the same
process (docs/design.md §5: these machines are shared and noisy, absolute numbers drift).

Targets live in BENCHMARKS ('module:function' strings, imported only when run; the function takes the
argparse namespace and returns a JSON-ready dict, printing its table unless `args.json`). Add yours there.

`world`: batched world steps/s with uniformly random actions, finished episodes reset inside `step` (so
episode generation, drawn from the world's pool, is included), on the train split and Test #1, for
B = 1, 128, 1024, 8192. The baseline is a plain Python loop over single episodes: K separate
`BatchedWorld(1)` objects stepped one after the other, measured in the same run (`speedup` = batched
episode-steps/s over the loop's). NumPy runs with one thread (OMP/BLAS thread variables set to 1).

Beside them, one episode at a time as users of Gymnasium step it: `gymnasium.make` of our registered env
(`hcrl_ros/InstructionGrid-v0`, the batch-size-one fast path, docs/design.md §3) and, when the optional
`minigrid` package is installed (`pip install .[bench]`), Minigrid's `MiniGrid-DoorKey-8x8-v0`, both with
uniformly random actions and a reset at each episode's end, in the same run ("not installed" otherwise).

`world --world 3d`: the 3D block world's first-person frames/s (docs/design.md §8) with random actions,
resets included, at B = 256 by default: the batched world with its fast renderer, the reference ray caster
rendering the same states, and the 2D world's steps/s at the same B, all in the same run.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

BENCHMARKS: dict[str, str] = {
    "world": "hcrl_ros.bench:bench_world",
    "nodes": "hcrl_ros.ros.bench_nodes:bench_nodes",  # lock-step rounds/s through the ROS nodes
    "recorder": "hcrl_ros.ros.recorder_node:bench",   # messages/s the recorder node writes, lost ones
    "train": "hcrl_ros.commands.bench_train:bench_train",  # each trainer's samples/s per precision vs its network
}

TARGET_STEPS_PER_S = 2_000_000  # the 2D world's goal: steps/s at B = 1024 on one core
MINIGRID_ENV_ID = "MiniGrid-DoorKey-8x8-v0"  # what users compare single-episode grid worlds with
TARGET_FRAMES_PER_S_3D = 5_000   # the 3D world's goal: frames/s at B >= 256 on one core


REPEATS = 5  # each cell is timed in this many slices; the best slice is reported (shared, noisy machines)


def _time_slices(run_chunk, chunk_work: int, min_seconds: float, repeats: int = REPEATS) -> dict:
    """Time `run_chunk()` (doing `chunk_work` episode-steps) in `repeats` slices of >= min_seconds / repeats.
    Returns the best and the median rate, in episode-steps per second."""
    rates, total_work, total_s = [], 0, 0.0
    for _ in range(repeats):
        work, start = 0, time.perf_counter()
        while True:
            run_chunk()
            work += chunk_work
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds / repeats:
                break
        rates.append(work / elapsed)
        total_work += work
        total_s += elapsed
    return {"steps_per_s": max(rates), "median_steps_per_s": float(np.median(rates)), "episode_steps": total_work,
            "seconds": round(total_s, 4)}


def _time_random_steps(world, num_actions: int, chunk: int, warmup: int, min_seconds: float, seed: int) -> dict:
    """_time_slices of `world` (2D or 3D, reset here) stepped with `chunk` rows of uniformly random actions
    (finished episodes reset inside `step`), after `warmup` of those steps."""
    world.reset()
    rng = np.random.default_rng(seed + 1)
    actions = rng.integers(0, num_actions, (chunk, world.num_envs))
    for i in range(min(chunk, warmup)):
        world.step(actions[i])

    def chunk_run():
        for row in actions:
            world.step(row)

    return _time_slices(chunk_run, chunk * world.num_envs, min_seconds)


def measure_batched(split: str, batch: int, min_seconds: float, seed: int = 0, forgiving: bool = False) -> dict:
    from .world.objects import NUM_ACTIONS
    from .world.world import BatchedWorld, WorldConfig
    world = BatchedWorld(batch, WorldConfig(split=split, forgiving=forgiving), seed=seed)
    r = _time_random_steps(world, NUM_ACTIONS, max(1, min(256, 2_000_000 // batch)), 5, min_seconds, seed)
    return {"split": split, "batch": batch, **r, "us_per_episode_step": 1e6 / r["steps_per_s"],
            "us_per_call": 1e6 * batch / r["steps_per_s"]}


def measure_python_loop(split: str, k: int, min_seconds: float, seed: int = 0, forgiving: bool = False) -> dict:
    """K separate BatchedWorld(1) objects, stepped in a Python loop (the per-episode reference)."""
    from .world.objects import NUM_ACTIONS
    from .world.world import BatchedWorld, WorldConfig
    config = WorldConfig(split=split, forgiving=forgiving)
    worlds = [BatchedWorld(1, config, seed=seed + i) for i in range(k)]
    for w in worlds:
        w.reset()
    rng = np.random.default_rng(seed + 1)
    actions = rng.integers(0, NUM_ACTIONS, (16, k, 1))

    def chunk_run():
        for row in actions:
            for w, a in zip(worlds, row):
                w.step(a)

    r = _time_slices(chunk_run, len(actions) * k, min_seconds)
    return {"split": split, "batch": 1, "worlds": k, **r, "us_per_episode_step": 1e6 / r["steps_per_s"]}


def measure_gym_env(env_id: str, min_seconds: float, seed: int = 0) -> dict:
    """Single steps/s of a Gymnasium env made by id: uniformly random actions, reset() when an episode ends."""
    import gymnasium as gym

    env = gym.make(env_id)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    actions = [env.action_space.sample() for _ in range(256)]

    def chunk_run():
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    r = _time_slices(chunk_run, len(actions), min_seconds)
    env.close()
    return {"env": env_id, **r, "us_per_step": 1e6 / r["steps_per_s"]}


def measure_single_episode_envs(min_seconds: float) -> dict:
    """Our registered env and (when installed) Minigrid's DoorKey-8x8, stepped as Gymnasium users do."""
    from .world import ENV_ID, register_envs

    register_envs()
    ours = measure_gym_env(ENV_ID, min_seconds)
    try:
        import minigrid  # noqa: F401  (importing it registers its envs)
    except ImportError:
        return {"ours": ours, "minigrid": "not installed (pip install .[bench])"}
    other = measure_gym_env(MINIGRID_ENV_ID, min_seconds)
    other["minigrid_version"] = getattr(minigrid, "__version__", "?")
    return {"ours": ours, "minigrid": other, "ratio_to_minigrid": ours["steps_per_s"] / other["steps_per_s"]}


def measure_world3d(split: str, batch: int, min_seconds: float, seed: int = 0) -> dict:
    """3D world steps (= first-person frames) per second, random actions, resets included."""
    from .world3d.blocks import NUM_ACTIONS
    from .world3d.world import BatchedWorld3D, World3DConfig
    world = BatchedWorld3D(batch, World3DConfig(split=split), seed=seed)
    r = _time_random_steps(world, NUM_ACTIONS, max(4, min(64, 16_384 // batch)), 1, min_seconds, seed)
    return {"split": split, "batch": batch, "frames_per_s": r["steps_per_s"],
            "median_frames_per_s": r["median_steps_per_s"], "frames": r["episode_steps"], "seconds": r["seconds"]}


def measure_reference_render(split: str, images: int, seed: int = 0) -> dict:
    """The reference ray caster's frames/s on `images` generated states with random poses."""
    from .world3d.render import reference_render
    from .world3d.world import BatchedWorld3D, World3DConfig
    world = BatchedWorld3D(images, World3DConfig(split=split), seed=seed)
    world.reset()
    rng = np.random.default_rng(seed + 1)
    pitch = rng.integers(-1, 2, images)
    start = time.perf_counter()
    reference_render(world.cells, world.agent, world.yaw, pitch)
    elapsed = time.perf_counter() - start
    return {"split": split, "images": images, "frames_per_s": images / elapsed, "seconds": round(elapsed, 4)}


# What the results of both world benchmarks say about how the world was stepped, and how and where it was timed.
_WORLD_STEPPING = {
    "actions": "uniformly random",
    "resets": "included (finished episodes reset inside step from the world's pool of generated episodes)",
}


def _timing_conditions() -> dict:
    return {
        "timing": f"best of {REPEATS} slices per cell (median also given)",
        "threads": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
        "numpy": np.__version__, "python": platform.python_version(), "machine": platform.machine(),
    }


def bench_world3d(args: argparse.Namespace) -> dict:
    batches = [int(b) for b in str(args.batch_sizes or "256").split(",")]
    splits = [s.strip() for s in str(args.splits).split(",")]
    seconds = float(args.seconds)
    rows = []
    for split in splits:
        reference = measure_reference_render(split, 16)
        for b in batches:
            r = measure_world3d(split, b, seconds)
            two_d = measure_batched("train" if split == "train" else "test1", b, seconds)
            r["reference_frames_per_s"] = reference["frames_per_s"]
            r["speedup_vs_reference"] = r["frames_per_s"] / reference["frames_per_s"]
            r["world2d_steps_per_s"] = two_d["steps_per_s"]
            r["ratio_to_world2d"] = r["frames_per_s"] / two_d["steps_per_s"]
            rows.append(r)
    at_target = [r for r in rows if r["batch"] >= 256]
    result = {
        "benchmark": "world", "world": "3d", **_WORLD_STEPPING,
        "image": "3x64x64 RGB uint8, fast renderer (per-pose ray classes)",
        "baselines": "the reference ray caster on 16 states of the split, and the 2D world at the same B, same run",
        **_timing_conditions(),
        "target_frames_per_s": TARGET_FRAMES_PER_S_3D,
        "meets_target": {f"{r['split']}@{r['batch']}": r["frames_per_s"] >= TARGET_FRAMES_PER_S_3D for r in at_target}
        or None,
        "results": rows,
    }
    if not args.json:
        print(f"3D world frames/s (64x64 RGB), random actions, resets included; numpy {np.__version__}, 1 thread; "
              f">= {seconds:g} s per cell, best of {REPEATS} slices (median beside)")
        print(f"{'split':<7} {'B':>6} {'frames/s':>10} {'(median)':>10} {'reference':>10} {'vs ref':>8} "
              f"{'2D steps/s':>12} {'3D/2D':>7}")
        for r in rows:
            print(f"{r['split']:<7} {r['batch']:>6} {r['frames_per_s']:>10,.0f} {r['median_frames_per_s']:>10,.0f} "
                  f"{r['reference_frames_per_s']:>10,.1f} {r['speedup_vs_reference']:>7.0f}x "
                  f"{r['world2d_steps_per_s']:>12,.0f} {r['ratio_to_world2d']:>7.4f}")
        for r in at_target:
            verdict = "meets" if r["frames_per_s"] >= TARGET_FRAMES_PER_S_3D else "below"
            print(f"B={r['batch']} {r['split']}: {r['frames_per_s']:,.0f} frames/s, {verdict} the "
                  f"{TARGET_FRAMES_PER_S_3D:,} target")
    return result


def bench_world(args: argparse.Namespace) -> dict:
    world = getattr(args, "world", "original")
    if world == "3d":
        return bench_world3d(args)
    forgiving = world == "forgiving"
    batches = [int(b) for b in str(args.batch_sizes or "1,128,1024,8192").split(",")]
    splits = [s.strip() for s in str(args.splits).split(",")]
    seconds = float(args.seconds)
    rows, loops = [], {}
    for split in splits:
        loop = measure_python_loop(split, 16, seconds, forgiving=forgiving)
        loops[split] = loop
        for b in batches:
            r = measure_batched(split, b, seconds, forgiving=forgiving)
            r["speedup_vs_python_loop"] = r["steps_per_s"] / loop["steps_per_s"]
            rows.append(r)
    at_target = [r for r in rows if r["batch"] == 1024]
    single = measure_single_episode_envs(seconds)
    result = {
        "benchmark": "world",
        "world": world,
        **_WORLD_STEPPING,
        "baseline": "16 separate BatchedWorld(1) objects stepped in a Python loop, same run",
        **_timing_conditions(),
        "target_steps_per_s_at_1024": TARGET_STEPS_PER_S,
        "meets_target": {r["split"]: r["steps_per_s"] >= TARGET_STEPS_PER_S for r in at_target} or None,
        "python_loop": loops,
        "results": rows,
        "single_episode_gym": single,
    }
    if not args.json:
        print(f"world steps/s, random actions, resets included; numpy {np.__version__}, 1 thread; "
              f">= {seconds:g} s per cell, best of {REPEATS} slices (median beside)")
        print(f"{'split':<7} {'B':>6} {'steps/s':>12} {'(median)':>12} {'us/episode-step':>16} {'us/step call':>13} "
              f"{'vs loop':>9}")
        for split in splits:
            loop = loops[split]
            print(f"{split:<7} {'loop':>6} {loop['steps_per_s']:>12,.0f} {loop['median_steps_per_s']:>12,.0f} "
                  f"{loop['us_per_episode_step']:>16.2f} {'':>13} {1:>8.1f}x   (16 BatchedWorld(1), Python loop)")
            for r in (r for r in rows if r["split"] == split):
                print(f"{split:<7} {r['batch']:>6} {r['steps_per_s']:>12,.0f} {r['median_steps_per_s']:>12,.0f} "
                      f"{r['us_per_episode_step']:>16.3f} {r['us_per_call']:>13.1f} "
                      f"{r['speedup_vs_python_loop']:>8.1f}x")
        for r in at_target:
            verdict = "meets" if r["steps_per_s"] >= TARGET_STEPS_PER_S else "below"
            print(f"B=1024 {r['split']}: {r['steps_per_s'] / 1e6:.2f} M steps/s, {verdict} the "
                  f"{TARGET_STEPS_PER_S / 1e6:g} M target")
        ours, other = single["ours"], single["minigrid"]
        print(f"single episode through gymnasium.make, random actions, resets included: {ours['env']} "
              f"{ours['steps_per_s']:,.0f} steps/s ({ours['us_per_step']:.1f} us/step)")
        if isinstance(other, str):
            print(f"  {MINIGRID_ENV_ID}: {other}")
        else:
            print(f"  {other['env']} (minigrid {other['minigrid_version']}) {other['steps_per_s']:,.0f} steps/s "
                  f"({other['us_per_step']:.1f} us/step): ours {single['ratio_to_minigrid']:.2f}x Minigrid's")
    return result


def main(args: argparse.Namespace) -> int:
    target = args.target
    if target not in BENCHMARKS:
        print(f"hcrl bench: unknown target {target!r} (known: {', '.join(BENCHMARKS)})", file=sys.stderr)
        return 2
    module, _, attr = BENCHMARKS[target].partition(":")
    result = getattr(importlib.import_module(module), attr)(args)
    if args.json:
        print(json.dumps(result))
    return 0
