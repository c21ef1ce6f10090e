"""Short real training runs: distillation of the subtask controller and imitation by the meta controller
measurably improve on a small world. The long learning checks (`-m slow`) train further and assert more."""
import dataclasses
import json
import os

import numpy as np
import pytest
import torch

from hcrl_ros.agents.config import SubtaskControllerConfig, SubtaskTrainingConfig
from hcrl_ros.agents.subtask_controller import SubtaskController
from hcrl_ros.precision import resolve_precision
from hcrl_ros.training.subtask import SubtaskRunOptions, evaluate_subtask, train_subtask

SMALL = SubtaskTrainingConfig(curriculum_map_sizes=(5,), object_density=(0.1, 0.3))


def _subtask_run(tmp_path, iterations, num_envs=512, **kw):
    options = SubtaskRunOptions(out_dir=str(tmp_path / "run"), distillation_iterations=iterations,
                                actor_critic_iterations=0, num_envs=num_envs, eval_every=10_000, eval_episodes=10,
                                checkpoint_every=10_000, log=False, analogy_pretrain_steps=200,
                                pool_stride=2, **kw)  # stride 2: 2.2x cheaper per sample, faster to start
    return train_subtask(SMALL, options)


def _success(model, episodes=300):
    return evaluate_subtask(model, "seen", episodes=episodes, seed=7, map_sizes=(5,), train_cfg=SMALL)


# The smallest subtask controller that still learns the small world within a few seconds: the paper's layers
# at a quarter of their widths (the shipped one's Pool stride 1 and linear Conv1 aside). A run starts from it
# through init_checkpoint, since the run options name no widths.
TINY = SubtaskControllerConfig(pool_stride=2, conv1_activation="linear", conv2_channels=16, conv3_channels=32,
                               fc1_units=64, fc1_factors=64, embedding_dim=32)
TINY_DISTILLATION = dict(num_envs=128, lr=3e-3)   # 300 iterations: about 6 s of one core here


@pytest.fixture(scope="module")
def tiny_distilled(tmp_path_factory):
    """A TINY controller before and after 300 distillation iterations (one run per module, seed 0):
    (untrained model, the run's directory)."""
    from hcrl_ros.agents.checkpoint import save_checkpoint
    root = tmp_path_factory.mktemp("tiny")
    torch.manual_seed(0)
    untrained = SubtaskController(TINY)
    save_checkpoint(root / "init.pt", untrained, untrained.config)
    best = _subtask_run(root, 300, init_checkpoint=str(root / "init.pt"), **TINY_DISTILLATION)
    assert best.exists()
    return untrained, root / "run"


def test_subtask_distillation_improves_success_and_resumes(tiny_distilled, tmp_path):
    """Distillation from the subtask expert, on the small world: success and reward rise clearly above the
    same network's untrained figures (fixed seeds; measured for seeds 0-4: +0.50 to +0.59 success, +2.0 to
    +2.5 reward). A resumed run continues at the stored iteration."""
    import shutil
    from hcrl_ros.agents.checkpoint import load_checkpoint
    untrained, run = tiny_distilled
    before = _success(untrained, 200)
    after = _success(SubtaskController.load(run / "latest.pt"), 200)
    assert after["success"] > before["success"] + 0.3, (before, after)  # seen here: 0.22 -> 0.81
    assert after["reward"] > before["reward"] + 1.5, (before, after)
    # Resuming from latest.pt continues at the stored iteration instead of starting over.
    shutil.copytree(run, tmp_path / "run")
    _subtask_run(tmp_path, 305, init_checkpoint=str(run.parent / "init.pt"), **TINY_DISTILLATION)
    assert load_checkpoint(tmp_path / "run" / "latest.pt", "subtask_controller").extra["iteration"] == 305
    # The run records the precision --precision auto resolved to on this CPU.
    assert json.loads((run / "run.json").read_text())["options"]["precision"] == resolve_precision("auto")


@pytest.mark.slow
@pytest.mark.timeout(1800)  # 1,500 iterations of the paper-sized network: ~9 min on these 2-core machines
def test_subtask_distillation_long(tmp_path):
    """`scripts/test -m slow`: longer distillation of the paper-sized network reaches a high success on seen
    subtasks of a small world."""
    _subtask_run(tmp_path, 1500)
    after = _success(SubtaskController.load(tmp_path / "run" / "latest.pt"))
    assert after["success"] > 0.9, after


@pytest.mark.slow
def test_subtask_distillation_of_the_paper_sized_network(tmp_path):
    """`-m slow`: 250 iterations of the paper-sized network (stride 2) from scratch, with the analogy
    pre-training, raise success and reward clearly (seen: 0.22 -> 0.83)."""
    torch.manual_seed(0)
    before = _success(SubtaskController())
    _subtask_run(tmp_path, 250)
    after = _success(SubtaskController.load(tmp_path / "run" / "latest.pt"))
    assert after["success"] > before["success"] + 0.3, (before, after)
    assert after["reward"] > before["reward"] + 1.5, (before, after)


def _termination_separation(model, seed=11):
    """How well beta tells the states that end a subtask from the others, on the policy's own episodes of
    the small world (256 episodes x 12 steps; the policy is the model's): (mean logit of the states that
    accomplished their subtask - mean logit of the other states, the share of (end, other) pairs ordered
    right (ROC AUC))."""
    from hcrl_ros.training.subtask import SubtaskRollout, subtask_world
    rollout = SubtaskRollout(subtask_world(SMALL, 256, seed=seed), model, torch.Generator().manual_seed(seed),
                             resolve_precision("auto"))
    batch, terms = rollout.collect(12, with_teacher=False)
    flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731
    with torch.no_grad():
        others = model.termination_logit((flat(batch["prev"]), flat(batch["obs"])), flat(batch["verb"]),
                                         flat(batch["target"]))
        last = model.termination_logit((terms["prev"], terms["obs"]), terms["verb"], terms["target"])
    ends = terms["label"] > 0
    pos, neg = last[ends], torch.cat([others, last[~ends]])
    assert len(pos) > 50
    auc = (pos[:, None] > neg[None, :]).float().mean() + 0.5 * (pos[:, None] == neg[None, :]).float().mean()
    return float(pos.mean() - neg.mean()), float(auc)


def test_termination_only_trains_the_termination_network_on_the_frozen_policy(tiny_distilled, tmp_path):
    """--termination-only from --init: a fresh termination network under a trained, frozen policy (the TINY
    one distilled above) starts to tell the states that end its subtasks from the others, and nothing but
    the termination network changes. (Measured, seeds 0-2, 100 iterations: logit gap 0.00 -> 0.27-0.48,
    AUC 0.50-0.57 -> 0.63-0.70; the Table-1 accuracy moves later: the `-m slow` version below.)"""
    from dataclasses import replace
    from hcrl_ros.agents.checkpoint import save_checkpoint
    _, run = tiny_distilled
    torch.manual_seed(0)
    policy = SubtaskController.load(run / "latest.pt")
    model = SubtaskController.with_termination_network(
        policy, SubtaskController(replace(TINY, termination_conv1_activation="linear")))
    save_checkpoint(tmp_path / "init.pt", model)
    gap_before, auc_before = _termination_separation(model)
    _subtask_run(tmp_path, 100, init_checkpoint=str(tmp_path / "init.pt"), termination_only=True,
                 termination_positive_weight=5.0, **TINY_DISTILLATION)
    trained = SubtaskController.load(tmp_path / "run" / "latest.pt")
    gap_after, auc_after = _termination_separation(trained)
    assert abs(gap_before) < 0.05 and gap_after > 0.1, (gap_before, gap_after)
    assert auc_after > max(auc_before, 0.5) + 0.03 and auc_after > 0.58, (auc_before, auc_after)
    old, new = model.state_dict(), trained.state_dict()
    changed = {k for k in old if not torch.equal(old[k], new[k])}
    assert changed and all(k.startswith("termination_network.") for k in changed), changed


@pytest.mark.slow
def test_termination_only_raises_the_termination_accuracy_under_the_shipped_policy(tmp_path):
    """`-m slow`: a fresh paper-sized termination network under the shipped policy, 120 iterations of 512
    episodes: the Table-1 termination accuracy rises (seeds 0, 1 here: 0.00 -> 0.78, 0.02 -> 0.76)."""
    from hcrl_ros.agents.checkpoint import save_checkpoint
    torch.manual_seed(0)
    shipped = SubtaskController.load("models/subtask_controller.pt")
    model = SubtaskController.with_termination_network(shipped, SubtaskController(SubtaskControllerConfig()))
    save_checkpoint(tmp_path / "init.pt", model)
    before = _success(model)
    _subtask_run(tmp_path, 120, init_checkpoint=str(tmp_path / "init.pt"), termination_only=True)
    trained = SubtaskController.load(tmp_path / "run" / "latest.pt")
    after = _success(trained)
    assert after["accuracy"] > before["accuracy"] + 0.3, (before, after)
    old, new = model.state_dict(), trained.state_dict()
    changed = {k for k in old if not torch.equal(old[k], new[k])}
    assert changed and all(k.startswith("termination_network.") for k in changed), changed


def test_list_rollout_labels_each_step_by_the_termination_oracle():
    """The list-world examples are (s_t, s_t+1; g_t) with g_t the scripted meta controller's subtask, labelled
    by whether the step did it: a `visit` labelled 1 stands the agent on its object in s_t+1 and not in s_t."""
    from hcrl_ros.training.subtask import _ListRollout
    from hcrl_ros.world.objects import AGENT_CHANNEL, FIRST_OBJECT_CHANNEL, VISIT
    from hcrl_ros.world.world import BatchedWorld, WorldConfig
    model = SubtaskController.load("models/subtask_controller.pt")
    rollout = _ListRollout(BatchedWorld(64, WorldConfig(split="train"), seed=3), model,
                           torch.Generator().manual_seed(0), resolve_precision("auto"))
    steps = [rollout.collect() for _ in range(30)]
    label = torch.cat([s["label"] for s in steps])
    assert 0 < int(label.sum()) < len(label)
    visits = 0
    for s in steps:
        for i in torch.nonzero((s["label"] == 1) & (s["verb"] == VISIT)).squeeze(1).tolist():
            o = int(s["target"][i])
            on = lambda frame: bool((frame[AGENT_CHANNEL] * frame[FIRST_OBJECT_CHANNEL + o]).any())  # noqa: E731
            assert on(s["obs"][i]) and not on(s["prev"][i])
            visits += 1
    assert visits > 0


def test_termination_only_with_list_worlds_trains_the_termination_network_alone(tmp_path):
    from hcrl_ros.agents.checkpoint import load_checkpoint
    _subtask_run(tmp_path, 3, num_envs=128, init_checkpoint="models/subtask_controller.pt", termination_only=True,
                 termination_list_share=0.5, termination_positive_weight=5.0)
    ckpt = load_checkpoint(tmp_path / "run" / "latest.pt", "subtask_controller")
    assert ckpt.extra["env_steps"] == 3 * 128   # 64 single-subtask and 64 list episodes stepped
    old = SubtaskController.load("models/subtask_controller.pt").state_dict()
    new = SubtaskController.load(tmp_path / "run" / "latest.pt").state_dict()
    changed = {k for k in old if not torch.equal(old[k], new[k])}
    assert changed and all(k.startswith("termination_network.") for k in changed), changed


def test_termination_list_share_needs_termination_only_and_a_share_below_one(tmp_path):
    with pytest.raises(ValueError, match="termination_only"):
        _subtask_run(tmp_path, 1, termination_list_share=0.5)
    with pytest.raises(ValueError, match="termination_list_share"):
        _subtask_run(tmp_path, 1, termination_list_share=1.0, termination_only=True, separate_termination=True)


def test_list_subtasks_pay_each_asked_subtask_as_a_single_subtask_episode():
    """`ListSubtasks` over the world's own steps (a twin world, same seed and actions): its rewards are the
    world's with the list's +1 moved to every accomplished subtask, and a subtask episode ends exactly when
    the scripted meta controller's subtask is done, changes, or the list ends."""
    from hcrl_ros.training.subtask import ListSubtasks
    from hcrl_ros.world.experts import near_optimal_subtasks, subtask_expert
    from hcrl_ros.world.objects import LIST_DONE_REWARD
    from hcrl_ros.world.world import BatchedWorld, WorldConfig
    lists, twin = ListSubtasks(BatchedWorld(32, WorldConfig(split="train"), seed=4)), BatchedWorld(
        32, WorldConfig(split="train"), seed=4)
    obs = lists.reset()
    assert np.array_equal(obs, twin.reset())
    rng = np.random.default_rng(0)
    returns = np.zeros(32)
    ends = switches = 0
    for _ in range(150):
        verb, target = lists.current_subtask()
        assert all(np.array_equal(a, b) for a, b in zip((verb, target), near_optimal_subtasks(twin)))
        action = subtask_expert(lists.world.obs, verb, target)[0]
        action = np.where(rng.random(32) < 0.2, rng.integers(0, 13, 32), action)   # some detours
        _, reward, ended, info = lists.step(action)
        _, world_reward, list_done, world_info = twin.step(action)
        accomplished = world_info.subtask_done(verb, target)
        assert np.array_equal(info.success, accomplished) and np.array_equal(info.list_done, list_done)
        moved = accomplished * 1.0 - (list_done & world_info.success)   # the list's +1 moved to each subtask
        assert np.allclose(reward, world_reward + LIST_DONE_REWARD * moved)
        switched = ~accomplished & ~list_done & ended
        assert np.array_equal(ended, accomplished | list_done | switched)
        returns += reward
        assert np.allclose(info.episode_return[ended], returns[ended])
        returns[ended] = 0.0
        ends, switches = ends + accomplished.sum(), switches + switched.sum()
    assert ends > 100 and switches > 0   # the expert accomplishes subtasks; enemies interrupt some


def test_actor_critic_with_list_rows_trains_on_both_and_counts_their_steps(tmp_path):
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.training.subtask import SubtaskRunOptions, train_subtask
    options = SubtaskRunOptions(out_dir=str(tmp_path / "run"), init_checkpoint="models/subtask_controller.pt",
                                distillation_iterations=0, actor_critic_iterations=2, num_envs=64,
                                actor_critic_list_share=0.25, eval_every=10_000, eval_episodes=4,
                                checkpoint_every=10_000, log=False)
    train_subtask(SMALL, options)
    ckpt = load_checkpoint(tmp_path / "run" / "latest.pt", "subtask_controller")
    assert ckpt.extra["env_steps"] == 2 * options.rollout_steps * 64   # 48 single-subtask rows, 16 list rows
    old = SubtaskController.load("models/subtask_controller.pt").state_dict()
    new = SubtaskController.load(tmp_path / "run" / "latest.pt").state_dict()
    assert not torch.equal(old["policy_head.weight"], new["policy_head.weight"])
    for bad, match in (({"actor_critic_list_share": 1.0}, "actor_critic_list_share must be"),
                       ({"actor_critic_list_share": 0.5, "table4": True}, "not with termination_only or table4")):
        with pytest.raises(ValueError, match=match):
            train_subtask(SMALL, SubtaskRunOptions(out_dir=str(tmp_path / "bad"), log=False, **bad))


def test_max_block_density_draws_the_training_worlds_up_to_it_and_is_recorded(tmp_path):
    """--max-block-density: the run's worlds draw their blocks' share from [0, SHARE] (run.json's train config,
    which the training world is built from); the world then has more blocks than appendix F's 0-10%; a share
    out of range is refused before anything runs."""
    from hcrl_ros.training.subtask import subtask_world
    options = SubtaskRunOptions(out_dir=str(tmp_path / "run"), init_checkpoint="models/subtask_controller.pt",
                                distillation_iterations=0, actor_critic_iterations=1, num_envs=16,
                                max_block_density=0.3, eval_every=10_000, eval_episodes=4,
                                checkpoint_every=10_000, log=False)
    train_subtask(SMALL, options)
    recorded = json.loads((tmp_path / "run" / "run.json").read_text())["train_config"]
    assert recorded["block_density"] == [0.0, 0.3]
    blocks = lambda cfg: subtask_world(cfg, 200, seed=3, map_sizes=(10,)).reset()[:, 1].mean()  # noqa: E731 (channel 1)
    dense = dataclasses.replace(SMALL, block_density=tuple(recorded["block_density"]))
    assert blocks(dense) > 2 * blocks(SMALL)
    for bad in (0.6, -0.1):
        with pytest.raises(ValueError, match="max_block_density must be in"):
            train_subtask(SMALL, SubtaskRunOptions(out_dir=str(tmp_path / "bad"), log=False, max_block_density=bad))


def test_termination_positive_weight_scales_the_terminal_states_loss():
    from hcrl_ros.training.subtask import _termination_loss
    torch.manual_seed(0)
    model = SubtaskController(SubtaskControllerConfig(pool_stride=2, separate_termination=True))
    obs = torch.zeros(2, 18, 10, 10, dtype=torch.uint8)
    terms = {"prev": obs, "obs": obs, "verb": torch.tensor([0, 0]), "target": torch.tensor([1, 1]),
             "label": torch.tensor([1.0, 0.0])}
    logit = model.termination_logit((obs, obs), terms["verb"], terms["target"]).detach()
    none = torch.empty(0)
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    expected = (4 * bce(logit[0], torch.tensor(1.0)) + bce(logit[1], torch.tensor(0.0))) / 2
    assert torch.allclose(_termination_loss(model, none, terms, positive_weight=4.0), expected, atol=1e-6)


def test_separate_termination_from_scratch_regularizes_both_embeddings(tmp_path):
    from hcrl_ros.agents.analogy import AnalogyRegularizer
    _subtask_run(tmp_path, 2, num_envs=64, separate_termination=True)
    model = SubtaskController.load(tmp_path / "run" / "latest.pt")
    regularizer = AnalogyRegularizer(seed=1)
    fresh = regularizer.loss(SubtaskController().embed)[1]["sim"]
    for embed, _ in model.embeddings():    # both pre-trained towards the analogies
        assert regularizer.loss(embed)[1]["sim"] < 0.1 * fresh, fresh


def test_meta_imitation_improves_success_on_one_instruction(tmp_path):
    """A few imitation iterations of the meta controller on the shipped subtask controller."""
    from hcrl_ros.agents.meta_controller import MetaController
    from hcrl_ros.training.meta import MetaRunOptions, MetaTrainingConfig, train_meta

    subtask = SubtaskController.load("models/subtask_controller.pt")
    cfg = MetaTrainingConfig(curriculum_lengths=(1,), teacher_drive_iterations=20)
    torch.manual_seed(0)

    def score(meta):
        from hcrl_ros.training.evaluation import evaluate
        from hcrl_ros.agents.hierarchical import HierarchicalAgent
        return evaluate(lambda world, seed, checkpoint=None: HierarchicalAgent(meta, subtask, world, seed=seed),
                        split="train", episodes=60, seed=3, num_instructions=1).success

    before = score(MetaController())
    options = MetaRunOptions(out_dir=str(tmp_path / "meta"), imitation_iterations=30, num_envs=64,
                             rollout_steps=2, eval_every=10_000, eval_episodes=4, checkpoint_every=10_000,
                             log=False)
    best = train_meta(cfg, options)
    after = score(MetaController.load(tmp_path / "meta" / "latest.pt"))
    assert after > before + 0.5, (before, after)  # seeds 0, 1 here: 0.03 -> 0.99, 0.04 -> 0.89
    # best.pt is picked on the validation split (7 instructions), as the run's latest.pt records.
    from hcrl_ros.agents.checkpoint import load_checkpoint
    record = load_checkpoint(best, MetaController.checkpoint_kind).extra
    assert record["eval_split"] == "validation" and 0 <= record["eval"]["success"] <= 1
    assert load_checkpoint(tmp_path / "meta" / "latest.pt", MetaController.checkpoint_kind).extra["select_split"] == "validation"


def test_per_subtask_breakdown_adds_up_to_the_totals():
    """`eval-subtask --per-subtask`: every subtask of the set appears, its episodes add up to the total, the
    per-subtask figures average back to the totals, and an accurate episode has neither error kind."""
    from hcrl_ros.world.tasks import VALIDATION_SUBTASKS, subtask_name
    res = evaluate_subtask(SubtaskController.load("models/subtask_controller.pt"), "validation", episodes=120,
                           seed=3, num_envs=60, per_subtask=True)
    rows = res["per_subtask"]
    assert sorted(r["subtask"] for r in rows) == sorted(subtask_name(*s) for s in VALIDATION_SUBTASKS)
    assert sum(r["episodes"] for r in rows) == res["episodes"] == 120
    for key in ("success", "accuracy", "reward"):
        assert sum(r[key] * r["episodes"] for r in rows) / 120 == pytest.approx(res[key])
    for r in rows:
        assert r["accuracy"] <= 1 - max(r["false_alarm"], r["missed_end"]) + 1e-9, r


def test_meta_actor_critic_fits_the_baseline_alone_first_then_moves_the_policy(tmp_path):
    """The actor-critic phase runs on its own batch shape (rows x steps), resumes from the imitation phase's
    latest.pt, and during the value warm-up changes only the baseline, not the policy's heads."""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.agents.meta_controller import MetaController
    from hcrl_ros.training.meta import MetaRunOptions, MetaTrainingConfig, train_meta

    cfg = MetaTrainingConfig(value_warmup_iterations=2, teacher_drive_iterations=2)

    def run(actor_critic_iterations):
        options = MetaRunOptions(out_dir=str(tmp_path / "meta"), imitation_iterations=3, num_envs=32,
                                 actor_critic_iterations=actor_critic_iterations, actor_critic_num_envs=16,
                                 actor_critic_rollout_steps=4, eval_every=10_000, eval_episodes=2,
                                 checkpoint_every=1, log=False, analogy=False)
        train_meta(cfg, options)
        ckpt = load_checkpoint(tmp_path / "meta" / "latest.pt", "meta_controller")
        return ckpt.extra, MetaController.load(tmp_path / "meta" / "latest.pt").state_dict()

    _, imitated = run(0)
    extra, warmed = run(2)
    assert extra["iteration"] == 5 and extra["env_steps"] == 3 * 32 * 2 + 2 * 16 * 4
    assert torch.equal(warmed["verb_head.weight"], imitated["verb_head.weight"])
    assert not torch.equal(warmed["value_head.0.weight"], imitated["value_head.0.weight"])
    _, tuned = run(4)
    assert not torch.equal(tuned["verb_head.weight"], warmed["verb_head.weight"])


def test_meta_best_checkpoint_by_reward_is_the_evaluation_with_the_highest_reward(tmp_path, monkeypatch):
    """`select_metric="reward"`: best.pt is the evaluation with the highest mean reward on the select split
    (the real evaluations, watched), and a resumed run with the other metric starts its record afresh."""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.training import meta as meta_training
    seen = []
    real = meta_training.evaluate_meta

    def watched(*args, **kwargs):
        res = real(*args, **kwargs)
        seen.append(res)
        return res
    monkeypatch.setattr(meta_training, "evaluate_meta", watched)
    cfg = meta_training.MetaTrainingConfig(value_warmup_iterations=1, teacher_drive_iterations=2)
    options = dict(out_dir=str(tmp_path / "meta"), imitation_iterations=3, num_envs=32, actor_critic_iterations=3,
                   actor_critic_num_envs=16, actor_critic_rollout_steps=4, eval_every=1, eval_episodes=8,
                   checkpoint_every=1, log=False, analogy=False, select_split="train")
    meta_training.train_meta(cfg, meta_training.MetaRunOptions(select_metric="reward", **options))
    best = load_checkpoint(tmp_path / "meta" / "best.pt", "meta_controller").extra
    rewards = [r["reward"] for r in seen]
    assert len(seen) == 6 and best["iteration"] == 1 + rewards.index(max(rewards))
    assert load_checkpoint(tmp_path / "meta" / "latest.pt", "meta_controller").extra["select_metric"] == "reward"
    seen.clear()
    meta_training.train_meta(cfg, meta_training.MetaRunOptions(select_metric="success", **{
        **options, "actor_critic_iterations": 4}))
    assert len(seen) == 1 and load_checkpoint(tmp_path / "meta" / "best.pt", "meta_controller").extra["iteration"] == 7


def _teachers_run(tmp_path, iterations, subtasks, num_envs):
    from hcrl_ros.training.teachers import TeacherRunOptions, train_teachers
    return train_teachers(SMALL, TeacherRunOptions(
        out_dir=str(tmp_path / "teachers"), subtasks=subtasks, iterations=iterations, num_envs=num_envs,
        eval_every=10_000, eval_episodes=10, checkpoint_every=10_000, log=False))


def test_teachers_train_only_their_subtasks_resume_and_refuse_others(tmp_path):
    """The paper's teachers (one network per subtask, trained together), here for two seen subtasks of a
    small world: a short actor-critic run moves both teachers; a resumed run continues at the stored
    iteration; a run directory holding teachers for other subtasks is refused. (That actor-critic raises
    their success needs ~40 iterations of 256 x 4 steps: the `-m slow` test below.)"""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.agents.subtask_controller import TeacherBank
    from hcrl_ros.world.tasks import SEEN_SUBTASKS
    subtasks = tuple(SEEN_SUBTASKS[:2])
    best = _teachers_run(tmp_path, 3, subtasks, 64)
    assert best.exists()
    bank = TeacherBank.load(tmp_path / "teachers" / "latest.pt")
    assert bank.subtasks == subtasks
    torch.manual_seed(0)
    fresh = TeacherBank(subtasks=subtasks)   # the run's initial weights (its seed 0)
    for before, after in zip(fresh.teachers, bank.teachers):
        assert not torch.equal(before.policy_head.weight, after.policy_head.weight)
    _teachers_run(tmp_path, 5, subtasks, 64)
    assert load_checkpoint(tmp_path / "teachers" / "latest.pt", "teacher_bank").extra["iteration"] == 5
    with pytest.raises(ValueError, match="other subtasks"):
        _teachers_run(tmp_path, 7, tuple(SEEN_SUBTASKS[2:4]), 64)


@pytest.mark.slow
def test_teachers_actor_critic_improves_success_and_resumes(tmp_path):
    """`-m slow`: a short actor-critic run (40 iterations of 256 x 4 steps) raises the two teachers' success
    on the small world; a resumed run continues at the stored iteration."""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.agents.subtask_controller import TeacherBank
    from hcrl_ros.training.teachers import evaluate_teachers
    from hcrl_ros.world.tasks import SEEN_SUBTASKS
    subtasks = tuple(SEEN_SUBTASKS[:2])
    torch.manual_seed(0)

    def success(bank):
        return evaluate_teachers(bank, episodes=300, seed=7, map_sizes=(5,), train_cfg=SMALL)["success"]

    before = success(TeacherBank(subtasks=subtasks))
    best = _teachers_run(tmp_path, 40, subtasks, 256)
    after = success(TeacherBank.load(tmp_path / "teachers" / "latest.pt"))
    assert after > before + 0.08, (before, after)    # seen here: 0.21 -> 0.40 (seeds 1, 2: +0.14, +0.06)
    assert best.exists()
    _teachers_run(tmp_path, 42, subtasks, 256)
    assert load_checkpoint(tmp_path / "teachers" / "latest.pt", "teacher_bank").extra["iteration"] == 42


def test_distillation_from_a_teacher_bank_follows_the_banks_policy(tmp_path):
    """`train-subtask --teacher BANK`: the student is pulled towards the bank's action distribution, not the
    subtask expert's. A bank whose every teacher always moves up makes the student move up."""
    from hcrl_ros.agents.checkpoint import save_checkpoint
    from hcrl_ros.agents.subtask_controller import TeacherBank
    from hcrl_ros.world.objects import ACTIONS, DIRECTIONS
    up = ACTIONS.index(f"move_{DIRECTIONS[0]}")
    bank = TeacherBank()
    with torch.no_grad():
        for teacher in bank.teachers:
            teacher.policy_head.weight.zero_()
            teacher.policy_head.bias.zero_()
            teacher.policy_head.bias[up] = 10.0
    save_checkpoint(tmp_path / "bank.pt", bank, bank.config, extra={"subtasks": [list(s) for s in bank.subtasks]})
    _subtask_run(tmp_path, 30, num_envs=128, teacher_checkpoint=str(tmp_path / "bank.pt"), teacher_action_prob=0.0)
    student = SubtaskController.load(tmp_path / "run" / "latest.pt")
    from hcrl_ros.training.subtask import subtask_world
    world = subtask_world(SMALL, 200, seed=5)
    obs = world.reset()
    verb, obj = (torch.as_tensor(x) for x in world.current_subtask())
    with torch.no_grad():
        p_up = student((torch.from_numpy(obs), torch.from_numpy(obs)), verb, obj).logits.softmax(-1)[:, up]
    assert p_up.mean() > 0.8, p_up.mean()   # 1/13 before


def test_flat_run_options_name_an_unknown_imitation_world():
    from hcrl_ros.training.run_options import FlatRunOptions
    assert FlatRunOptions().imitation_world == "original"
    with pytest.raises(ValueError, match="imitation_world 'easy'"):
        FlatRunOptions(imitation_world="easy")


def test_meta_training_worlds_leave_the_per_type_cap_to_the_run_options():
    """Uncapped training worlds (the default) hold types beyond max(2, needed) instances; capped ones never."""
    from hcrl_ros.training.meta import MetaRunOptions, MetaTrainingConfig, instruction_world
    from hcrl_ros.world.objects import FIRST_OBJECT_CHANNEL, NUM_OBJECTS

    def excess_copies(cap):
        world = instruction_world(MetaTrainingConfig(), 256, 3, forgiving=False, lengths=(1, 2, 3, 4),
                                  max_objects_per_type=cap)
        world.reset()
        counts = world.obs[:, FIRST_OBJECT_CHANNEL:FIRST_OBJECT_CHANNEL + NUM_OBJECTS].sum((2, 3))   # [B, 15]
        needed = np.zeros_like(counts)
        for row in range(world.num_envs):
            for kind, obj in world.instructions[row, :world.num_instructions[row]]:
                needed[row, obj] += 1
        return int((counts > np.maximum(2, needed)).sum())

    assert MetaRunOptions().max_objects_per_type == 0
    assert excess_copies(2) == 0
    assert excess_copies(0) > 20


def test_action_quality_of_the_expert_and_of_a_uniform_policy():
    """evaluate_subtask(action_quality=True): all of the expert's probability is on optimal actions and none
    on blocked moves; a uniform policy puts 1/13 on each action, so both figures sit strictly between."""
    from hcrl_ros.agents.subtask_controller import SubtaskOutput
    from hcrl_ros.world.experts import subtask_expert

    class Expert(torch.nn.Module):
        def forward(self, obs, verb, obj):
            optimal = torch.from_numpy(subtask_expert(obs[1].numpy(), verb.numpy(), obj.numpy())[1])
            return SubtaskOutput(torch.where(optimal, 0.0, -1e9), torch.zeros(len(verb)), torch.zeros(len(verb)))

    class Uniform(torch.nn.Module):
        def forward(self, obs, verb, obj):
            return SubtaskOutput(torch.zeros(len(verb), 13), torch.zeros(len(verb)), torch.zeros(len(verb)))

    expert = evaluate_subtask(Expert(), "seen", episodes=40, seed=2, map_sizes=(6,), action_quality=True)
    q = expert["action_quality"]
    assert q["optimal_mass"] == pytest.approx(1.0) and q["blocked_mass"] == q["detour_blocked_mass"] == 0.0, q
    assert 0 < q["detour_episode_share"] < 0.5 and q["detour_episode_success"] == q["other_episode_success"] == 1.0, q
    uniform = evaluate_subtask(Uniform(), "seen", episodes=40, seed=2, map_sizes=(6,), action_quality=True)
    q = uniform["action_quality"]
    assert 1 / 13 - 1e-6 <= q["optimal_mass"] < 0.5 and 0 < q["blocked_mass"] <= 4 / 13 + 1e-6, q
    # Where the way closer is blocked, a uniform policy runs into it with at least 1/13 of its mass.
    assert 0 < q["detour_share"] < 0.5 and q["detour_blocked_mass"] >= 1 / 13 - 1e-6, q
    # More of its episodes meet a detour than the expert's: it wanders, the expert goes the shortest way.
    assert q["detour_episode_share"] > expert["action_quality"]["detour_episode_share"], q
    assert 0 <= q["detour_episode_success"] <= 1 and 0 <= q["other_episode_success"] <= 1, q


def test_termination_in_lists_counts_missed_ends_and_false_alarms():
    """A termination signal stuck at 1 misses no end and raises an alarm on every other step; stuck at 0 it
    misses every end; the shipped one misses few. Episodes are a fixed number per row."""
    from hcrl_ros.training.subtask import termination_in_lists
    model = SubtaskController.load("models/subtask_controller.pt")
    res = termination_in_lists(model, "train", episodes=20, seed=2, batch=10)
    assert res["episodes"] == 20 and res["ends"] > 20
    assert sum(r["steps"] for r in res["per_subtask"]) == res["steps"]
    assert res["missed"] < 0.1 * res["ends"]
    head = model.termination_network.termination_head
    with torch.no_grad():
        head.weight.zero_()
        head.bias.fill_(10.0)
    always = termination_in_lists(model, "train", episodes=20, seed=2, batch=10)
    assert always["missed"] == 0 and always["false_alarms"] == always["steps"] - always["ends"]
    with torch.no_grad():
        head.bias.fill_(-10.0)
    never = termination_in_lists(model, "train", episodes=20, seed=2, batch=10)
    assert never["missed"] == never["ends"] and never["false_alarms"] == 0


def test_precision_auto_follows_the_cpu_flags():
    """--precision auto: bf16 only on a CPU with native bf16 (AMX or AVX512_BF16 in /proc/cpuinfo)."""
    from hcrl_ros.precision import parse_cpuinfo
    amx = parse_cpuinfo("processor\t: 0\nmodel name\t: Intel Xeon Platinum 8481C\nflags\t\t: fpu avx512f amx_bf16 "
                        "amx_tile\n\nprocessor\t: 1\nmodel name\t: other\nflags\t\t: fpu\n")
    assert amx == {"model": "Intel Xeon Platinum 8481C", "native_bf16_flags": ["amx_bf16"]}
    assert parse_cpuinfo("model name\t: AMD EPYC 7B13\nflags\t\t: fpu avx2 avx512f\n")["native_bf16_flags"] == []
    assert resolve_precision("fp32") == "fp32" and resolve_precision("bf16") == "bf16"
    assert resolve_precision("auto") in ("fp32", "bf16")
    with pytest.raises(ValueError, match="expected one of auto, fp32, bf16"):
        resolve_precision("fp16")


def test_run_clock_keeps_the_first_iteration_and_evaluations_out_of_the_rate(monkeypatch):
    """RunClock's samples/s: iterations 2.. over their own time, an evaluation inside that window subtracted."""
    from hcrl_ros.training import run_loop
    now = [100.0]
    monkeypatch.setattr(run_loop.time, "perf_counter", lambda: now[0])
    clock = run_loop.RunClock()
    now[0] += 5.0                     # first iteration: 5 s of lazy start
    clock.iteration_done(64)
    for _ in range(4):                # then 4 iterations of 0.5 s, 64 rows each
        now[0] += 0.5
        clock.iteration_done(64)
    with clock.evaluation():          # an evaluation of 3 s, then one more iteration
        now[0] += 3.0
    now[0] += 0.5
    clock.iteration_done(64)
    with clock.evaluation():          # an evaluation after the last iteration counts in no window
        now[0] += 7.0
    assert clock.first_iteration_s == 5.0 and clock.samples == 6 * 64
    assert clock.samples_per_s() == 5 * 64 / 2.5
    assert clock.as_dict()["eval_s"] == 10.0


def test_run_loop_keeps_its_cadence_the_best_score_and_resumes(tmp_path, capsys):
    """RunLoop on a toy model: a status line every log_every iterations, an evaluation every eval_every and at
    the end keeping best.pt at the best score, latest.pt every checkpoint_every and at the end; a second run
    resumes from latest.pt (weights, optimizer, iteration, best score, samples) and goes on to its total."""
    from dataclasses import dataclass
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.training.run_loop import RunLoop

    @dataclass
    class Options:
        device: str = "cpu"
        log: bool = True
        log_every: int = 2
        eval_every: int = 3
        checkpoint_every: int = 4

    class Toy(torch.nn.Linear):
        checkpoint_kind = "toy"
        config = {"features": 1}

    scores = {3: 0.5, 6: 0.9, 7: 0.1, 9: 0.2, 10: 0.3}

    def train(total):
        torch.manual_seed(0)
        model = Toy(1, 1)
        run = RunLoop(Options(), tmp_path, total)
        optimizer = run.resume(model, lambda _: torch.optim.SGD(model.parameters(), lr=0.1))
        for iteration in run.iterations(lambda it: (scores[it], {"score": scores[it]}), {"note": "kept"}):
            loss = model(torch.ones(1, 1)).pow(2).sum()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            run.iteration_done(8, lambda: (f"it {run.iteration}", {"loss": loss.item()}))
        return model

    first = train(7)
    printed = capsys.readouterr().out
    assert [line.split(" ")[1] for line in printed.splitlines()] == ["2", "4", "6"]
    latest = load_checkpoint(tmp_path / "latest.pt", "toy").extra
    assert (latest["iteration"], latest["env_steps"], latest["best_score"], latest["note"]) == (7, 56, 0.9, "kept")
    best = load_checkpoint(tmp_path / "best.pt", "toy").extra
    assert (best["iteration"], best["score"]) == (6, 0.9)
    resumed = train(10)
    assert "resumed" in capsys.readouterr().out
    assert torch.equal(load_checkpoint(tmp_path / "latest.pt", "toy").state_dict["weight"], resumed.weight.detach())
    assert not torch.equal(first.weight, resumed.weight)
    assert load_checkpoint(tmp_path / "latest.pt", "toy").extra["env_steps"] == 80
    assert load_checkpoint(tmp_path / "best.pt", "toy").extra["iteration"] == 6   # 0.2, 0.3 < 0.9
    assert json.loads((tmp_path / "timing.json").read_text())["iterations"] == 3


def test_bench_train_times_a_trainer_beside_its_bare_network():
    """`hcrl bench train` on one tiny cell: the trainer's steady samples/s, its bare network's, their ratio."""
    import argparse
    from hcrl_ros.commands.bench_train import bench_train
    result = bench_train(argparse.Namespace(trainers="subtask_distillation", precisions="auto", batch=8,
                                            iterations=3, json=True, threads="1", check=False, device="cpu"))
    (cell,) = result["cells"]
    assert cell["precision"] == resolve_precision("auto") == result["auto"]
    assert cell["samples_per_s"] > 0 and cell["bare_samples_per_s"] > 0
    assert cell["ratio"] == cell["samples_per_s"] / cell["bare_samples_per_s"]
    (threads,) = result["threads"]  # one thread, and one-thread trainers side by side, one a core
    cores = os.cpu_count() or 1
    assert threads["threads_1"] > 0 and threads[f"side_by_side_{cores}"] > 0
    assert threads["best"] in ("threads_1", f"side_by_side_{cores}")


def test_the_device_check_runs_a_trainer_on_the_device_and_on_the_cpu():
    """`hcrl bench train --check` (scripts/device_check) on one tiny trainer, the CPU as its device: the same seed
    gives the same trained weights twice (on a GPU, how far apart they come out is the figure)."""
    import argparse
    from hcrl_ros.commands.bench_train import bench_train
    result = bench_train(argparse.Namespace(trainers="meta_imitation", precisions="auto", batch=8, iterations=2,
                                            json=True, threads="", check=True, device="cpu"))
    (cell,) = result["device_check"]
    assert cell["device"] == "cpu" and cell["samples_per_s"] > 0 and cell["cpu_samples_per_s"] > 0
    assert cell["weights_apart"] == 0.0


def test_soft_imitation_labels_are_the_teachers_own_and_the_pointer_loss_reaches_the_gate():
    """Soft scheme: the shift and update labels follow the teacher's own progress (forward exactly where the
    world's current instruction moved), whatever the agent's blended pointer; -log p_t[k] has a gradient on
    the update gate. Labels from a diffuse pointer's argmax kept the pointer diffusing (docs/experiments.md §5)."""
    from hcrl_ros.agents.meta_controller import MetaController, MetaControllerConfig
    from hcrl_ros.training.meta import MetaTrainingConfig, _Driver, _soft_pointer_loss, instruction_world

    torch.manual_seed(0)
    meta = MetaController(MetaControllerConfig(update_scheme="soft"))
    subtask = SubtaskController.load("models/subtask_controller.pt")
    world = instruction_world(MetaTrainingConfig(), 64, 5, forgiving=False, lengths=(2, 3), max_objects_per_type=2)
    driver = _Driver(world, meta, subtask, seed=0, precision="fp32")
    driver.step(None, with_teacher=True)  # first decisions: every row updates
    moved_rows = 0
    for _ in range(12):
        before = world.current_instruction.copy()
        driver.step(None, with_teacher=True)
        started = driver.agent.state.started.numpy()
        diffuse = driver.agent.state._replace(pointer=torch.full_like(driver.agent.state.pointer, 0.05))
        driver.agent.state, kept = diffuse, driver.agent.state
        label = driver.teacher()
        driver.agent.state = kept
        moved = started & (world.current_instruction != before)
        assert torch.equal(label.shift_index, torch.from_numpy(np.where(moved, 2, 1)))  # stay 1, forward 2
        assert bool(label.update[torch.from_numpy(moved)].all())
        moved_rows += int(moved.sum())
    assert moved_rows > 0

    records = [driver.step(None, with_teacher=True)]
    state = records[0]["state"]
    memory, mask = meta.encode_instructions(*records[0]["memory_rows"])
    out = meta(records[0]["obs"], records[0]["termination"], state, memory, mask)
    _soft_pointer_loss(out, state, records).backward()
    assert meta.update_head.weight.grad.abs().sum() > 0
