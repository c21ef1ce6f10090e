"""The flat baseline: its pointer, its conditioning on the retrieved instruction, checkpoints, evaluation by
name, and a short real training run that measurably improves it."""
import numpy as np
import pytest
import torch

from hcrl_ros.agents.checkpoint import CheckpointError, save_checkpoint
from hcrl_ros.agents.flat_controller import FlatAgent, FlatController, FlatControllerConfig
from hcrl_ros.agents.meta_controller import MetaController
from hcrl_ros.training.evaluation import evaluate
from hcrl_ros.world.world import BatchedWorld, WorldConfig

B = 6


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return FlatController().eval()


def _world(lengths=(3,), seed=0, **kw):
    world = BatchedWorld(B, WorldConfig(split="train", num_instructions=lengths, **kw), seed=seed)
    world.reset()
    return world


def test_shapes_and_the_pointer_moves_by_the_shift_and_stays_one_hot(model):
    world = _world()
    memory, mask = model.encode_instructions(world.instructions, world.num_instructions)
    state = model.initial_state(memory)
    assert torch.equal(state.retrieved, memory[:, 0])     # r_{-1}: the first instruction
    obs = torch.from_numpy(world.obs)
    shift_index = torch.tensor([0, 1, 2, 2, 1, 0])               # -1, 0, +1, ...
    with torch.no_grad():
        out = model((obs, obs), state, memory, mask, shift_index=shift_index)
    assert out.action_logits.shape == (B, 13) and out.shift_logits.shape == (B, 3) and out.value.shape == (B,)
    # From slot 0 a -1 shift stays at slot 0 (mass past the end stays at that end).
    assert out.pointer.argmax(1).tolist() == [0, 0, 1, 1, 0, 0]
    assert torch.allclose(out.pointer.sum(1), torch.ones(B))
    assert torch.allclose(out.read, torch.einsum("bl,bld->bd", out.pointer, memory))


def test_one_instruction_memory_keeps_r_fixed_as_in_pre_training(model):
    """With one instruction the pointer cannot leave it: r_t is that instruction at every step."""
    world = _world(lengths=(1,))
    agent = FlatAgent(model, world, greedy=False, seed=0)
    first = agent.state.retrieved.clone()
    running = np.ones(B, dtype=bool)
    for _ in range(5):
        running &= ~world.step(agent.act())[2]
    assert running.any()
    rows = torch.from_numpy(running)
    assert torch.allclose(agent.state.retrieved[rows], first[rows])
    assert (agent.state.pointer[rows].argmax(1) == 0).all()


def test_the_action_depends_on_the_instruction_through_predicted_weights(model):
    world = _world()
    memory, mask = model.encode_instructions(world.instructions, world.num_instructions)
    obs = torch.from_numpy(world.obs)
    state = model.initial_state(memory)
    with torch.no_grad():
        h1, _ = model.context((obs, obs), state)
        other = state._replace(retrieved=memory[:, 0].flip(0))     # another row's instruction
        h2, _ = model.context((obs, obs), other)
        z1, z2 = model.instruction_mlp(state.retrieved), model.instruction_mlp(other.retrieved)
        k1, k2 = model.conv1.predict_weight(z1), model.conv1.predict_weight(z2)
    assert not torch.allclose(k1, k2)             # Conv1's kernel is predicted from r_{t-1}
    assert not torch.allclose(h1, h2)


def test_checkpoint_round_trip_and_wrong_kind(tmp_path, model):
    path = tmp_path / "flat.pt"
    save_checkpoint(path, model, model.config, {"iteration": 0})
    loaded = FlatController.load(path)
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    with pytest.raises(CheckpointError, match="kind"):
        MetaController.load(path)
    with pytest.raises(ValueError, match="pool_stride"):
        FlatControllerConfig(pool_stride=3)


def test_eval_by_name_needs_a_checkpoint_and_runs_with_one(tmp_path, model):
    path = tmp_path / "flat.pt"
    save_checkpoint(path, model, model.config, {})
    with pytest.raises(ValueError, match="needs --checkpoint"):
        evaluate("flat", split="train", episodes=4)
    res = evaluate("flat", split="train", episodes=8, checkpoint=str(path))
    assert res.episodes == 8 and res.paper_row == "Flat"


def _expert_cross_entropy(model, config) -> float:
    """Mean cross-entropy of the model's action distribution to the Near-Optimal expert's, over the states
    the model itself reaches (8 steps of 256 episodes): the quantity pre-training minimises (DAgger)."""
    import torch.nn.functional as F
    from hcrl_ros.training.flat import expert_labels
    world = BatchedWorld(256, config, seed=11)
    world.reset()
    agent = FlatAgent(model, world, greedy=False, seed=0)
    total = 0.0
    for _ in range(8):
        labels, shift_index = expert_labels(world, agent.state.pointer)
        with torch.no_grad():
            out = model((torch.from_numpy(agent.prev_obs), torch.from_numpy(world.obs)), agent.state,
                        agent.memory, agent.mask, shift_index=shift_index)
        total += -(labels * F.log_softmax(out.action_logits.float(), -1)).sum(1).mean().item() / 8
        _, _, done, _ = world.step(agent.act())
        agent.reset(np.flatnonzero(done))
    return total


def test_short_training_run_brings_the_policy_towards_the_expert(tmp_path):
    """Pre-training on single instructions (imitation of the Near-Optimal expert) on small maps. The flat
    controller's success moves little in a few dozen iterations (seeds 0-2 after 120: +0.00 to +0.05), so
    this asserts on what imitation minimises: the cross-entropy to the expert's actions drops from uniform
    (ln 13 = 2.56) to 1.96-2.01 after 40 iterations of 128 one-step rows for seeds 0, 1 and 2."""
    from hcrl_ros.training.flat import FlatRunOptions, train_flat
    from hcrl_ros.training.meta import MetaTrainingConfig

    cfg = MetaTrainingConfig(curriculum_map_sizes=(5,), teacher_drive_iterations=20)
    small = WorldConfig(split="train", num_instructions=(1,), map_sizes=(5,), forgiving=True)
    torch.manual_seed(0)
    before = _expert_cross_entropy(FlatController(), small)
    options = FlatRunOptions(out_dir=str(tmp_path / "flat"), pretrain_iterations=40, imitation_iterations=0,
                             num_envs=128, rollout_steps=1, eval_every=10_000, eval_episodes=4, checkpoint_every=10_000, log=False)
    train_flat(cfg, options)
    after = _expert_cross_entropy(FlatController.load(tmp_path / "flat" / "latest.pt"), small)
    assert after < before - 0.3, (before, after)


def test_init_starts_from_a_checkpoint_with_its_shape(tmp_path):
    """`hcrl train-flat --init FILE` (the shipped file predates the trunk options): the run's model has the
    file's config and, before its first update, the file's weights; the trunk options do not apply."""
    from hcrl_ros.training.flat import FlatRunOptions, train_flat
    from hcrl_ros.training.meta import MetaTrainingConfig

    torch.manual_seed(3)
    source = FlatController(FlatControllerConfig(pool_stride=1, conv1_activation="relu"))
    save_checkpoint(tmp_path / "source.pt", source, source.config, {})
    options = FlatRunOptions(out_dir=str(tmp_path / "flat"), init_checkpoint=str(tmp_path / "source.pt"),
                             pool_stride=2, conv1_activation="linear", pretrain_iterations=0, imitation_iterations=1,
                             num_envs=8, rollout_steps=1, eval_every=10_000, eval_episodes=2, checkpoint_every=10_000,
                             log=False)
    train_flat(MetaTrainingConfig(curriculum_map_sizes=(5,)), options)
    trained = FlatController.load(tmp_path / "flat" / "latest.pt")
    assert trained.config == source.config
    moved = [name for name, p in trained.state_dict().items() if not torch.equal(p, source.state_dict()[name])]
    assert 0 < len(moved) < len(source.state_dict())  # one small update: some weights moved, from the file's


def test_teacher_share_falls_to_its_floor_and_a_floor_above_the_start_is_refused():
    """`hcrl train-flat --teacher-share-floor F`: DAgger's hand-over falls from 0.5 to F and stays there."""
    from hcrl_ros.training.flat import FlatRunOptions
    from hcrl_ros.training.meta import teacher_share

    assert [teacher_share(i, 300) for i in (0, 150, 300, 1000)] == [0.5, 0.25, 0.0, 0.0]
    assert [teacher_share(i, 300, 0.25) for i in (0, 150, 300, 1000)] == [0.5, 0.375, 0.25, 0.25]
    with pytest.raises(ValueError, match="teacher_share_floor 0.7"):
        FlatRunOptions(teacher_share_floor=0.7)
