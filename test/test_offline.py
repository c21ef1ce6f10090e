"""Offline trainer: episodes rebuilt from a bag recorded through the nodes equal the in-process episodes step
for step; truncated bags, dropped messages, aborted episodes and duplicates are handled (broken episodes
skipped and counted by reason, the rest kept); V-trace; a short offline run improves imitation and success;
the meta target learns the recorded decisions and refuses bad input.

One bag of the experts (`hcrl run --episodes 40 --bag`) is recorded once per module (by the first test that
needs it, through the conftest `process` fixture) and reused.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from hcrl_ros.bags import BagDamageWarning, BagReader, BagWriter, read_episodes
from hcrl_ros.world.experts import ExpertAgent
from hcrl_ros.world.world import BatchedWorld, WorldConfig

EPISODES, SEED = 40, 5
_BAG: dict = {}


def expert_bag(process, tmp_path_factory):
    """The module's bag of EPISODES expert episodes (split train, seed SEED), recorded on first use."""
    if "path" not in _BAG:
        bag = tmp_path_factory.mktemp("offline") / "expert"
        run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", "--episodes", str(EPISODES), "--split",
                       "train", "--seed", str(SEED), "--bag", str(bag), "--json", "--namespace", "/hcrl_offline_test",
                       "--timeout", "240"], name="hcrl-run-offline")
        assert run.wait(300) == 0, run.output()[-3000:]
        result = json.loads(next(line for line in run.output().splitlines() if line.startswith("{")))
        assert result["completed_episodes"] == EPISODES and result["aborted_episodes"] == 0
        _BAG["path"] = bag
        _BAG["episodes"], _BAG["report"] = read_episodes(bag)
    return _BAG["path"]


def in_process(episodes: int, seed: int) -> list[dict]:
    """The same episodes on BatchedWorld(1) with the world's own Near-Optimal ExpertAgent."""
    world = BatchedWorld(1, WorldConfig(split="train"), seed)
    world.reset()
    agent = ExpertAgent("near-optimal")
    out = []
    for _ in range(episodes):
        instructions = world.instruction_list(0)
        obs, actions, rewards, subtasks = [world.obs[0].copy()], [], [], []
        while True:
            a = agent.act(world)
            subtasks.append((int(agent.last_subtask[0][0]), int(agent.last_subtask[1][0])))
            next_obs, reward, done, info = world.step(a)
            actions.append(int(a[0]))
            rewards.append(float(reward[0]))
            if done[0]:
                obs.append(info.terminal_observation[0].copy())
                out.append({"instructions": instructions, "observations": np.stack(obs), "actions": actions,
                            "rewards": np.float32(rewards), "subtasks": subtasks, "success": bool(info.success[0]),
                            "return": float(info.episode_return[0])})
                break
            obs.append(next_obs[0].copy())
    return out


def rewrite(src, dest, keep=lambda m: [(m.topic, m.data)], chunk_size=256 * 1024):
    """Copy a bag message by message through BagWriter; keep(m) -> list of (topic, data) to write instead."""
    reader = BagReader(src, decode=True)
    with BagWriter(dest, chunk_size=chunk_size) as writer:
        for m in reader:
            if m.topic not in writer.topics:
                t = reader.topics[m.topic]
                writer.add_topic(m.topic, t.type, t.offered_qos_profiles, t.type_description_hash, t.definition)
            for topic, data in keep(m):
                writer.write(topic, data, m.log_time, m.publish_time)
    return dest


def assert_same_episode(a, b):
    assert (a.episode, a.steps, a.success, a.episode_return) == (b.episode, b.steps, b.success, b.episode_return)
    for name in ("observations", "actions", "rewards", "subtasks", "terminated", "termination_subtask"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


# ------------------------------------------------------------------------------------------- reconstruction
def test_bag_episodes_equal_the_in_process_episodes(process, tmp_path_factory):
    bag = expert_bag(process, tmp_path_factory)
    episodes, report = _BAG["episodes"], _BAG["report"]
    assert report.episodes == EPISODES and report.skipped_total == 0 and not report.damage
    expected = in_process(EPISODES, SEED)
    assert [ep.episode for ep in episodes] == list(range(EPISODES))
    for ep, ref in zip(episodes, expected):
        assert [f"{t}" for t in ep.instruction_texts] == [i.text for i in ref["instructions"]]
        assert np.array_equal(ep.instruction_kinds, [i.kind for i in ref["instructions"]])
        assert ep.observations.shape == ref["observations"].shape
        assert np.array_equal(ep.observations, ref["observations"]), f"episode {ep.episode}: observations"
        assert ep.actions.tolist() == ref["actions"], f"episode {ep.episode}: actions"
        assert np.array_equal(ep.rewards, ref["rewards"]), f"episode {ep.episode}: rewards"
        assert [tuple(g) for g in ep.subtasks.tolist()] == ref["subtasks"], f"episode {ep.episode}: subtasks"
        assert ep.success == ref["success"] and ep.episode_return == pytest.approx(ref["return"], abs=1e-4)
        assert ep.has_summary and ep.seed == SEED and ep.split == "train"
        # the experts are deterministic (probability 1, no distribution) and their termination is the oracle:
        # what they recorded equals what the world's rules recompute from the recorded transitions
        assert (ep.action_probability == 1.0).all() and ep.action_probabilities is None
        assert np.array_equal(ep.recorded_termination_labels(), ep.termination_labels())
        assert tuple(ep.termination_subtask[0]) == (-1, -1)            # no subtask in force at step 0
        assert np.array_equal(ep.termination_subtask[1:], ep.subtasks[:-1])  # beta(s_t, g_{t-1})
    assert sum(ep.termination_labels().sum() for ep in episodes) > EPISODES   # subtasks were accomplished
    # a bare .mcap file reads the same
    mcap = next(bag.glob("*.mcap"))
    again, _ = read_episodes(mcap)
    assert len(again) == EPISODES
    assert_same_episode(again[-1], episodes[-1])


def test_truncated_bag_keeps_the_complete_episodes(process, tmp_path_factory, tmp_path):
    bag = expert_bag(process, tmp_path_factory)
    small = rewrite(bag, tmp_path / "small", chunk_size=4096)       # many chunks, so a cut keeps a prefix
    mcap = next(small.glob("*.mcap"))
    data = mcap.read_bytes()
    for fraction in (0.6, 0.57, 0.54, 0.51, 0.48):  # a cut inside an episode (not right after its end)
        mcap.write_bytes(data[: int(len(data) * fraction)])
        last = list(BagReader(small, on_damage="ignore"))[-1]
        if last.type == "hcrl_msgs/msg/Observation" and not last.message.done:
            break
    with pytest.warns(BagDamageWarning):
        episodes, report = read_episodes(small)
    full = _BAG["episodes"]
    assert 0 < len(episodes) < EPISODES
    for a, b in zip(episodes, full):
        assert_same_episode(a, b)
    assert dict(report.skipped) == {"incomplete_at_end": 1}, report.as_dict()
    assert report.damage and "truncated" in report.damage[0]


def test_dropped_observation_skips_that_episode_only(process, tmp_path_factory, tmp_path):
    bag = expert_bag(process, tmp_path_factory)

    def drop(m):
        if m.type == "hcrl_msgs/msg/Observation" and (m.message.episode, m.message.step) == (2, 5):
            return []
        return [(m.topic, m.data)]

    episodes, report = read_episodes(rewrite(bag, tmp_path / "gap", drop))
    assert dict(report.skipped) == {"missing_observation": 1}
    assert report.details[0][1:3] == (2, "missing_observation")
    assert [e.episode for e in episodes] == [e for e in range(EPISODES) if e != 2]
    for a in episodes:
        assert_same_episode(a, _BAG["episodes"][a.episode])


def test_aborted_episode_and_duplicates(process, tmp_path_factory, tmp_path):
    from rclpy.serialization import serialize_message

    from hcrl_ros.ros.convert import summary_msg

    bag = expert_bag(process, tmp_path_factory)

    def abort_3_and_repeat_4(m):
        msg = m.message
        if msg.episode == 3 and m.type == "hcrl_msgs/msg/EpisodeSummary":
            aborted = summary_msg(episode=3, steps=10, episode_return=-1.0, success=False, aborted=True,
                                  abort_reason="no action within action_timeout", instructions_completed=0,
                                  num_instructions=int(msg.num_instructions), split="train", seed=SEED)
            return [(m.topic, serialize_message(aborted))]
        if msg.episode == 3 and getattr(msg, "step", 0) >= 10:
            return []                                                # the episode stopped at step 10
        if msg.episode == 4 and m.type in ("hcrl_msgs/msg/Observation", "hcrl_msgs/msg/Action"):
            return [(m.topic, m.data), (m.topic, m.data)]            # re-sent copies
        return [(m.topic, m.data)]

    episodes, report = read_episodes(rewrite(bag, tmp_path / "aborted", abort_3_and_repeat_4))
    assert dict(report.skipped) == {"aborted": 1}
    assert [e.episode for e in episodes] == [e for e in range(EPISODES) if e != 3]
    assert report.duplicates == _BAG["report"].duplicates + 2 * _BAG["episodes"][4].steps + 1
    assert_same_episode(next(e for e in episodes if e.episode == 4), _BAG["episodes"][4])


def test_training_and_reading_need_no_rclpy(process, tmp_path_factory):
    bag = expert_bag(process, tmp_path_factory)
    code = ("import sys; import hcrl_ros.training.offline as o; from hcrl_ros.bags import read_episodes; "
            f"eps, rep = read_episodes({str(bag)!r}); assert len(eps) == {EPISODES}, rep.as_dict(); "
            "assert 'rclpy' not in sys.modules, 'rclpy imported'; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


# ------------------------------------------------------------------------------------------------- learning
def test_vtrace_on_policy_is_gae_lambda_1_and_truncates():
    from hcrl_ros.training.offline_core import vtrace
    from hcrl_ros.training.optim import gae

    g = torch.Generator().manual_seed(0)
    T, B = 6, 5
    r, v, boot = torch.randn(T, B, generator=g), torch.randn(T, B, generator=g), torch.randn(B, generator=g)
    mask = torch.ones(T, B, dtype=torch.bool)
    vs, pg = vtrace(torch.zeros(T, B), r, v, boot, mask, 0.99)
    adv, ret = gae(r, v, torch.zeros(T, B), boot, 0.99, 1.0)
    assert torch.allclose(vs, ret, atol=1e-5) and torch.allclose(pg, adv, atol=1e-5)
    # a window of 3 valid steps bootstraps from its own bootstrap value, and nothing leaks from the padding
    mask[3:, 1] = False
    vs, _ = vtrace(torch.zeros(T, B), r, v, boot, mask, 0.99)
    _, ret3 = gae(r[:3, 1:2], v[:3, 1:2], torch.zeros(3, 1), boot[1:2], 0.99, 1.0)
    assert torch.allclose(vs[:3, 1], ret3[:, 0], atol=1e-5) and (vs[3:, 1] == 0).all()
    # pi/mu > 1 is truncated to 1 (rho_bar = c_bar = 1): the same targets as on-policy
    vs_big, _ = vtrace(torch.full((T, B), 2.0), r, v, boot, torch.ones(T, B, dtype=torch.bool), 0.99)
    assert torch.allclose(vs_big, ret, atol=1e-5)
    # pi/mu < 1 shrinks the correction towards V
    vs_small, _ = vtrace(torch.full((T, B), -50.0), r, v, boot, torch.ones(T, B, dtype=torch.bool), 0.99)
    assert torch.allclose(vs_small, v, atol=1e-5)


def test_short_offline_run_improves_imitation_and_success(process, tmp_path_factory, tmp_path):
    """300 distillation iterations of 256 samples of a quarter-width controller (about 5 s of one core
    here): imitation cross-entropy falls several-fold and the greedy success on the seen subtasks rises
    above the untrained network's (fixed seeds)."""
    from hcrl_ros.agents.checkpoint import save_checkpoint
    from hcrl_ros.agents.config import SubtaskControllerConfig
    from hcrl_ros.agents.subtask_controller import SubtaskController
    from hcrl_ros.training.offline import OfflineOptions, train_offline
    from hcrl_ros.training.offline_subtask import SubtaskDataset, imitation_loss
    from hcrl_ros.training.subtask import evaluate_subtask

    expert_bag(process, tmp_path_factory)
    dataset = SubtaskDataset.from_episodes(_BAG["episodes"])
    assert dataset.num_steps == sum(e.steps for e in _BAG["episodes"])  # train split: seen subtasks only
    torch.manual_seed(0)
    # The paper's layers at a quarter of their widths (as test_training.TINY), the run started from it (--init).
    tiny = SubtaskControllerConfig(pool_stride=2, conv1_activation="linear", conv2_channels=16, conv3_channels=32,
                                   fc1_units=64, fc1_factors=64, embedding_dim=32)
    before_model = SubtaskController(tiny)
    save_checkpoint(tmp_path / "init.pt", before_model, before_model.config)
    before = imitation_loss(before_model, dataset)
    # Greedy evaluation: a near-uniform untrained policy, sampled, already succeeds ~10% of the time by
    # random walk within 50 steps; its argmax (a fixed action) almost never does, so greedy success shows what
    # the network learned.
    before_success = evaluate_subtask(before_model, "seen", 500, seed=1, greedy=True)["success"]
    result = train_offline(None, OfflineOptions(out_dir=str(tmp_path / "run"), iterations=300, batch_size=256,
                                                lr=3e-3, eval_every=0, checkpoint_every=10**9, log=False,
                                                init=str(tmp_path / "init.pt")),
                           dataset=dataset)
    model = SubtaskController.load(result["best"])
    assert model.config == tiny
    after = imitation_loss(model, dataset)
    after_success = evaluate_subtask(model, "seen", 500, seed=1, greedy=True)["success"]
    assert after["cross_entropy"] < 0.25 * before["cross_entropy"], (before, after)  # seen: 2.57 -> 0.10
    assert after["accuracy"] > 0.9
    # (measured: 0.010 -> 0.046 (seed 0); behaviour cloning of 40 episodes' ~1,100 expert steps generalises
    # only so far to new maps, see README "Offline training" for how success grows with the number of episodes)
    assert after_success >= before_success + 0.02, (before_success, after_success)


def test_vtrace_phase_resumes_and_recorded_labels(process, tmp_path_factory, tmp_path):
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.training.offline import OfflineOptions, train_offline

    bag = expert_bag(process, tmp_path_factory)
    out = tmp_path / "run"
    opts = dict(out_dir=str(out), batch_size=64, eval_every=0, checkpoint_every=2, log=False, max_episodes=5,
                analogy_pretrain_steps=0)
    first = train_offline([bag], OfflineOptions(iterations=2, ac_iterations=2, **opts))
    assert first["iterations"] == 4 and first["reading"]["episodes"] == 5
    assert load_checkpoint(out / "latest.pt", "subtask_controller").extra["iteration"] == 4
    second = train_offline([bag], OfflineOptions(iterations=2, ac_iterations=4, labels="recorded", **opts))
    assert second["iterations"] == 6 and np.isfinite(second["last"]["value"])
    assert load_checkpoint(out / "latest.pt", "subtask_controller").extra["iteration"] == 6


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device"))])
def test_offline_runs_on_the_device_and_record_it(device, process, tmp_path_factory, tmp_path, capsys):
    """`--device` for both learners (distillation, then V-trace; the meta learner validated over its subtask
    controller, the subtask learner not): the run's first line names the device; run.json, latest.pt and
    best.pt (the meta learner's from its validation, the subtask learner's written at the end) record it."""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.training.offline import OfflineOptions, train_offline

    bag = expert_bag(process, tmp_path_factory)
    for controller, eval_every in (("subtask", 0), ("meta", 2)):
        out = tmp_path / controller
        train_offline([bag], OfflineOptions(out_dir=str(out), controller=controller, device=device, iterations=1,
                                            ac_iterations=1, batch_size=32, horizon=4, eval_every=eval_every,
                                            eval_episodes=2, checkpoint_every=2, log=False, max_episodes=3,
                                            analogy_pretrain_steps=0))
        resolved = "cpu" if device == "cpu" else "cuda:0"
        assert capsys.readouterr().out.splitlines()[0].startswith(f"device {resolved} (asked for")
        assert json.loads((out / "run.json").read_text())["options"]["device"] == resolved
        assert [load_checkpoint(out / name, None).extra["device"] for name in ("latest.pt", "best.pt")] == \
            [resolved] * 2


# ------------------------------------------------------------------------------------------- meta target
TINY_META = dict(word_dim=32, subtask_embedding_dim=32, joint_dim=64, context_dim=64, fc1_factors=64,
                 shift_hidden=64, goal_hidden=64)


def test_meta_target_learns_the_recorded_decisions_and_resumes(process, tmp_path_factory, tmp_path):
    """A quarter-width hard meta controller, 150 distillation iterations of 128 steps of the 40 recorded
    expert episodes (a few seconds): its greedy decisions come to match the recorded ones far above chance;
    then V-trace iterations resume the run from latest.pt, which records the frozen subtask controller."""
    from hcrl_ros.agents.checkpoint import load_checkpoint, save_checkpoint
    from hcrl_ros.agents.meta_controller import MetaController, MetaControllerConfig
    from hcrl_ros.training.offline import OfflineOptions, train_offline
    from hcrl_ros.training.offline_meta import MetaDataset, decision_agreement

    expert_bag(process, tmp_path_factory)
    episodes = _BAG["episodes"]
    ds = MetaDataset.from_episodes(episodes)
    assert ds.num_steps == sum(e.steps for e in episodes) and ds.episodes == EPISODES
    starts = ~ds.started
    assert starts.sum() == EPISODES and ds.update[starts].all() and (ds.termination[starts] == 1).all()
    # the scripted meta controller's labels: its own update decisions, plus where its pointer moved alone
    recorded = np.concatenate([e.update for e in episodes])
    assert (ds.update >= recorded).all() and ds.relabelled == int((ds.update & ~recorded).sum())
    assert (ds.mu == 1.0).all()                        # deterministic decisions: rho = min(1, pi)
    assert set(np.unique(ds.shift_index)) <= {1, 2}          # it only stays or moves forward

    torch.manual_seed(0)
    tiny = MetaController(MetaControllerConfig(**TINY_META))
    save_checkpoint(tmp_path / "init.pt", tiny, tiny.config)
    before = decision_agreement(tiny, ds)
    out = tmp_path / "run"
    opts = dict(controller="meta", out_dir=str(out), batch_size=128, lr=3e-3, eval_every=0, checkpoint_every=10**9,
                log=False, init=str(tmp_path / "init.pt"))
    result = train_offline(None, OfflineOptions(iterations=150, **opts), dataset=ds)
    model = MetaController.load(result["latest"])
    assert model.config == tiny.config
    after = decision_agreement(model, ds)
    assert after["loss"] < 0.5 * before["loss"], (before, after)
    assert after["subtask_accuracy"] > 0.6, after          # chance: 1 in 45 subtasks
    assert after["update_accuracy"] > max(before["update_accuracy"], 0.85), (before, after)
    second = train_offline(None, OfflineOptions(iterations=150, ac_iterations=3, **opts), dataset=ds)
    assert second["iterations"] == 153 and np.isfinite(second["last"]["value"])
    latest = load_checkpoint(out / "latest.pt", "meta_controller")
    assert latest.extra["iteration"] == 153 and latest.extra["subtask_checkpoint"] == "models/subtask_controller.pt"


def test_meta_target_bad_input(process, tmp_path_factory, tmp_path, capsys):
    """A bag without SubtaskArguments, a checkpoint of the wrong kind as the frozen subtask controller or as
    --init: one line each, exit code 2."""
    from hcrl_ros.cli import main

    bag = expert_bag(process, tmp_path_factory)

    def without_subtasks(m):
        if m.type == "hcrl_msgs/msg/SubtaskArguments" or getattr(m.message, "episode", 0) >= 3:
            return []
        return [(m.topic, m.data)]

    stripped = rewrite(bag, tmp_path / "no_subtasks", without_subtasks)
    base = ["train-offline", "--controller", "meta", "--iterations", "1", "--eval-every", "0", "--no-log"]
    assert main(base + ["--bags", str(stripped), "--out", str(tmp_path / "a")]) == 2
    said = capsys.readouterr().out
    assert "needs every step's SubtaskArguments" in said and "missing_subtask 3" in said, said
    assert main(base + ["--bags", str(bag), "--out", str(tmp_path / "b"),
                        "--subtask-checkpoint", "models/meta_controller.pt"]) == 2
    said = capsys.readouterr().out
    assert "wrong kind of checkpoint: holds 'meta_controller', expected 'subtask_controller'" in said, said
    assert main(base + ["--bags", str(bag), "--out", str(tmp_path / "c"),
                        "--init", "models/subtask_controller.pt"]) == 2
    said = capsys.readouterr().out
    assert "holds 'subtask_controller', expected 'meta_controller'" in said, said
