"""Parameter-prediction layers, the subtask controller (both architectures), the teachers, and the config."""
import dataclasses

import pytest
import torch
import torch.nn.functional as F

from hcrl_ros.agents import (FactorizedPredictedLinear, PredictedConv2d, SubtaskController, SubtaskControllerConfig,
                             SubtaskOutput, SubtaskTrainingConfig, TeacherBank, TeacherConfig, TeacherNetwork)
from hcrl_ros.world.objects import NUM_ACTIONS, NUM_CHANNELS
from hcrl_ros.world.tasks import SEEN_SUBTASKS

torch.set_num_threads(1)


def _obs(b, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(b, 2 * NUM_CHANNELS, 10, 10, generator=g) < 0.2).to(torch.uint8)


# ---------------------------------------------------------------- layers
@pytest.mark.parametrize("k,pad", [(1, 0), (3, 1), (3, 0), (1, 1)])
def test_predicted_conv_shapes_and_matches_per_sample_conv(k, pad):
    torch.manual_seed(0)
    layer = PredictedConv2d(embed_dim=8, in_channels=5, out_channels=4, kernel_size=k, padding=pad)
    layer.bias.data.normal_()
    x, e = torch.randn(3, 5, 6, 6), torch.randn(3, 8)
    y = layer(x, e)
    side = 6 + 2 * pad - k + 1
    assert y.shape == (3, 4, side, side)
    w = layer.predict_weight(e)
    assert w.shape == (3, 4, 5, k, k)
    for i in range(3):  # the batched (grouped / bmm) path equals one ordinary convolution per sample
        ref = F.conv2d(x[i:i + 1], w[i], layer.bias, padding=pad)
        torch.testing.assert_close(y[i:i + 1], ref, rtol=1e-5, atol=1e-5)
    # channels-last input gives the same result (the 1x1 fast path has its own branch for it)
    y_cl = layer(x.contiguous(memory_format=torch.channels_last), e)
    torch.testing.assert_close(y_cl, y, rtol=1e-5, atol=1e-5)


def test_factorized_predicted_linear_shape_and_formula():
    torch.manual_seed(0)
    layer = FactorizedPredictedLinear(embed_dim=6, in_features=10, out_features=7, factors=4)
    x, e = torch.randn(5, 10), torch.randn(5, 6)
    y = layer(x, e)
    assert y.shape == (5, 7)
    gate = layer.gate(e)  # [5, 4]
    for i in range(5):    # y = W' diag(u(e)) W x + b
        ref = layer.decode.weight @ torch.diag(gate[i]) @ layer.encode.weight @ x[i] + layer.decode.bias
        torch.testing.assert_close(y[i], ref, rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------- subtask controller
@pytest.mark.parametrize("arch", ["parameter_prediction", "concat"])
def test_controller_output_shapes_and_input_forms(arch):
    torch.manual_seed(0)
    model = SubtaskController(SubtaskControllerConfig(architecture=arch))
    obs = _obs(6)
    verb, obj = torch.tensor([0, 1, 2, 0, 1, 2]), torch.tensor([0, 3, 5, 7, 11, 14])
    out = model(obs, verb, obj)
    assert isinstance(out, SubtaskOutput)
    assert out.logits.shape == (6, NUM_ACTIONS)
    assert out.termination_logit.shape == (6,) and out.value.shape == (6,)
    assert out.termination_prob.min() >= 0 and out.termination_prob.max() <= 1
    assert all(t.dtype == torch.float32 for t in out)
    # a (previous, current) pair of [B, 18, 10, 10], float input and numpy input all give the same outputs
    pair = model((obs[:, :NUM_CHANNELS], obs[:, NUM_CHANNELS:]), verb, obj)
    as_float = model(obs.float(), verb, obj)
    as_numpy = model(obs.numpy(), verb.numpy(), obj.numpy())
    for other in (pair, as_float, as_numpy):
        for a, b in zip(out, other):
            torch.testing.assert_close(a, b)
    assert model.embed(verb, obj).shape == (6, model.config.embedding_dim)
    with pytest.raises(ValueError, match="36"):
        model(obs[:, :NUM_CHANNELS], verb, obj)


@pytest.mark.parametrize("arch", ["parameter_prediction", "concat"])
def test_outputs_depend_on_subtask_and_gradients_reach_embedding(arch):
    torch.manual_seed(0)
    model = SubtaskController(SubtaskControllerConfig(architecture=arch))
    obs = _obs(1).repeat(4, 1, 1, 1)          # the same observation under four subtasks
    verb, obj = torch.tensor([0, 1, 2, 0]), torch.tensor([0, 0, 0, 9])
    out = model(obs, verb, obj)
    for i in range(1, 4):
        assert not torch.allclose(out.logits[0], out.logits[i]), f"subtask {i} gives subtask 0's logits"
    (out.logits.sum() + out.termination_logit.sum() + out.value.sum()).backward()
    assert model.verb_embedding.grad is not None and model.verb_embedding.grad[[0, 1, 2]].abs().sum() > 0
    assert model.object_embedding.grad[[0, 9]].abs().sum() > 0
    assert model.object_embedding.grad[5].abs().sum() == 0   # unused objects get no gradient


def test_predicted_conv1_output_depends_on_subtask():
    torch.manual_seed(0)
    model = SubtaskController()
    x = _obs(1).float().repeat(3, 1, 1, 1)
    e = model.embed(torch.tensor([0, 1, 1]), torch.tensor([2, 2, 4]))
    h = model.conv1(x, e)
    assert h.shape == (3, 3, 10, 10)
    assert not torch.allclose(h[0], h[1]) and not torch.allclose(h[1], h[2])
    h.sum().backward()
    assert model.conv1.generator.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("stride", [2, 1])
def test_controller_matches_reference_nchw_computation(stride):
    """The channels-last / pool-before-ReLU fast path computes the paper's layer stack exactly (for both
    pooling strides: 10x10 -> 5x5 or 9x9)."""
    torch.manual_seed(0)
    model = SubtaskController(SubtaskControllerConfig(pool_stride=stride))
    obs, verb, obj = _obs(5), torch.tensor([0, 1, 2, 1, 0]), torch.tensor([1, 4, 8, 12, 14])
    x = obs.float()
    e = model.embed(verb, obj)
    w1 = model.conv1.predict_weight(e)
    h = torch.cat([F.conv2d(x[i:i + 1], w1[i], model.conv1.bias) for i in range(5)])
    h = F.max_pool2d(F.relu(model.conv2(F.relu(h))), 2, stride)
    assert h.shape[-1] == (5 if stride == 2 else 9)
    h = F.relu(model.conv3(h)).permute(0, 2, 3, 1).flatten(1)
    h = F.relu(model.fc1(h, e))
    out = model(obs, verb, obj)
    torch.testing.assert_close(out.logits, model.policy_head(h), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out.value, model.value_head(h).squeeze(-1), rtol=1e-4, atol=1e-5)


def test_separate_termination_network_gives_beta_and_nothing_else(tmp_path):
    """with_termination_network(actor, terminator): the actor's policy and value, the terminator's beta,
    beta's gradient only in the termination network, both embeddings exposed, and a checkpoint round trip."""
    from hcrl_ros.agents.checkpoint import save_checkpoint
    torch.manual_seed(0)
    actor = SubtaskController(SubtaskControllerConfig(pool_stride=1))
    terminator = SubtaskController(SubtaskControllerConfig(pool_stride=2))
    model = SubtaskController.with_termination_network(actor, terminator)
    assert model.config.separate_termination and model.termination_network.config.pool_stride == 2
    assert not hasattr(model, "termination_head") and len(model.embeddings()) == 2
    obs, verb, obj = _obs(5), torch.tensor([0, 1, 2, 1, 0]), torch.tensor([1, 4, 8, 12, 14])
    out, a, t = model(obs, verb, obj), actor(obs, verb, obj), terminator(obs, verb, obj)
    torch.testing.assert_close(out.logits, a.logits)
    torch.testing.assert_close(out.value, a.value)
    torch.testing.assert_close(out.termination_logit, t.termination_logit)
    out.termination_logit.sum().backward()
    reached = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert "termination_network.verb_embedding" in reached
    assert all(n.startswith("termination_network.") for n in reached), reached
    save_checkpoint(tmp_path / "c.pt", model)
    torch.testing.assert_close(SubtaskController.load(tmp_path / "c.pt")(obs, verb, obj).termination_logit,
                               out.termination_logit)
    with pytest.raises(ValueError, match="embedding_dim"):
        SubtaskController.with_termination_network(actor, SubtaskController(SubtaskControllerConfig(embedding_dim=32)))
    # A terminator with a termination network of its own gives that network.
    again = SubtaskController.with_termination_network(actor, model)
    torch.testing.assert_close(again(obs, verb, obj).termination_logit, out.termination_logit)
    torch.testing.assert_close(again(obs, verb, obj).logits, out.logits)
    # An actor with a termination network of its own gets the new one instead.
    swapped = SubtaskController.with_termination_network(model, SubtaskController(SubtaskControllerConfig()))
    torch.testing.assert_close(swapped(obs, verb, obj).logits, out.logits)
    assert not torch.allclose(swapped(obs, verb, obj).termination_logit, out.termination_logit)


def test_several_terminators_give_the_average_of_their_termination_networks():
    torch.manual_seed(0)
    actor = SubtaskController(SubtaskControllerConfig(pool_stride=1))
    a, b = (SubtaskController(SubtaskControllerConfig(pool_stride=2)) for _ in range(2))
    model = SubtaskController.with_termination_network(actor, a, b)
    single = SubtaskController.with_termination_network(actor, a)
    for name, p in model.termination_network.state_dict().items():
        torch.testing.assert_close(p, (a.state_dict()[name] + b.state_dict()[name]) / 2)
    assert not torch.equal(model.termination_network.conv3.weight, single.termination_network.conv3.weight)
    torch.testing.assert_close(SubtaskController.with_termination_network(actor, a, a).state_dict(),
                               single.state_dict())
    obs, verb, obj = _obs(3), torch.tensor([0, 1, 2]), torch.tensor([1, 4, 8])
    torch.testing.assert_close(model(obs, verb, obj).logits, actor(obs, verb, obj).logits)
    with pytest.raises(ValueError, match="share one termination network config"):
        SubtaskController.with_termination_network(actor, a, SubtaskController(SubtaskControllerConfig(pool_stride=1)))
    with pytest.raises(ValueError, match="at least one"):
        SubtaskController.with_termination_network(actor)


def test_bf16_autocast_runs_and_stays_close():
    torch.manual_seed(0)
    model = SubtaskController()
    obs, verb, obj = _obs(8), torch.randint(0, 3, (8,)), torch.randint(0, 15, (8,))
    ref = model(obs, verb, obj)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(obs, verb, obj)
    assert out.logits.dtype == torch.float32  # heads run in float32
    torch.testing.assert_close(out.logits, ref.logits, rtol=0.1, atol=0.05)


def test_initial_policy_is_near_uniform():
    torch.manual_seed(0)
    out = SubtaskController()(_obs(16), torch.randint(0, 3, (16,)), torch.randint(0, 15, (16,)))
    p = out.logits.softmax(-1)
    assert (p - 1 / NUM_ACTIONS).abs().max() < 0.02


# ---------------------------------------------------------------- teachers
def test_teacher_network_shapes():
    torch.manual_seed(0)
    teacher = TeacherNetwork()
    out = teacher(_obs(4))
    assert out.logits.shape == (4, NUM_ACTIONS) and out.value.shape == (4,)
    one_frame = TeacherNetwork(TeacherConfig(frames=1))
    assert one_frame(_obs(4)[:, :NUM_CHANNELS]).logits.shape == (4, NUM_ACTIONS)


def test_teacher_bank_routes_each_sample_to_its_own_teacher():
    torch.manual_seed(0)
    subtasks = SEEN_SUBTASKS[:3]
    bank = TeacherBank(subtasks=subtasks)
    obs = _obs(6)
    verb = torch.tensor([s[0] for s in subtasks] * 2)
    obj = torch.tensor([s[1] for s in subtasks] * 2)
    out = bank(obs, verb, obj)
    for i in range(6):
        ref = bank.teacher(int(verb[i]), int(obj[i]))(obs[i:i + 1])
        torch.testing.assert_close(out.logits[i:i + 1], ref.logits, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(out.value[i:i + 1], ref.value, rtol=1e-5, atol=1e-6)
    missing = next(s for s in SEEN_SUBTASKS if s not in subtasks)
    with pytest.raises(KeyError, match="no teacher"):
        bank(obs[:1], torch.tensor([missing[0]]), torch.tensor([missing[1]]))


# ---------------------------------------------------------------- config
def test_training_config_holds_paper_values_and_round_trips():
    cfg = SubtaskTrainingConfig()
    assert (cfg.lr_distillation, cfg.lr_actor_critic, cfg.rmsprop_alpha, cfg.rmsprop_eps) == (1e-3, 1e-4, 0.97, 1e-6)
    assert (cfg.gamma, cfg.gae_lambda, cfg.termination_weight) == (0.99, 0.96, 0.1)
    assert cfg.episodes_per_iteration == 128
    assert cfg.analogy.tau_dis == cfg.analogy.tau_diff == 3.0
    assert cfg.entropy_at(0) == 0.01 and cfg.entropy_at(3750) == pytest.approx(0.005) and cfg.entropy_at(9000) == 0
    assert SubtaskTrainingConfig.from_dict(cfg.to_dict()) == cfg
    assert SubtaskControllerConfig.from_dict(SubtaskControllerConfig().to_dict()) == SubtaskControllerConfig()
    with pytest.raises(ValueError, match="unknown field"):
        SubtaskControllerConfig.from_dict({"embeding_dim": 3})
    with pytest.raises(ValueError, match="architecture"):
        SubtaskControllerConfig(architecture="film")
    assert dataclasses.is_dataclass(cfg)


def test_conv1_activation_linear_passes_negative_responses_and_relu_cuts_them():
    """conv1_activation: 'relu' zeroes Conv1's negative responses (the cell reads as empty), 'linear' keeps
    them, so a cell type Conv1 maps below zero in every channel still reaches Conv2 and still learns."""
    torch.manual_seed(0)
    linear = SubtaskController(SubtaskControllerConfig(conv1_activation="linear"))
    relu = SubtaskController(SubtaskControllerConfig(conv1_activation="relu"))
    relu.load_state_dict(linear.state_dict())
    with torch.no_grad():  # every kernel weight negative, zero bias: all of Conv1's responses <= 0
        linear.conv1.generator.weight.abs_().neg_()
        relu.conv1.generator.weight.copy_(linear.conv1.generator.weight)
    obs, verb, obj = _obs(4), torch.tensor([0, 1, 2, 1]), torch.tensor([1, 4, 8, 12])
    out_linear, out_relu = linear(obs, verb, obj), relu(obs, verb, obj)
    blank = relu(torch.zeros_like(obs), verb, obj)
    torch.testing.assert_close(out_relu.logits, blank.logits)    # under ReLU the map is invisible
    assert not torch.allclose(out_linear.logits, blank.logits)
    out_relu.logits.sum().backward()
    out_linear.logits.sum().backward()
    assert relu.conv1.generator.weight.grad is None or relu.conv1.generator.weight.grad.abs().sum() == 0
    assert linear.conv1.generator.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="conv1_activation"):
        SubtaskControllerConfig(conv1_activation="tanh")


def test_termination_network_keeps_its_own_conv1_activation():
    torch.manual_seed(0)
    actor = SubtaskController(SubtaskControllerConfig(pool_stride=1, conv1_activation="linear"))
    terminator = SubtaskController(SubtaskControllerConfig(pool_stride=2, conv1_activation="relu"))
    model = SubtaskController.with_termination_network(actor, terminator)
    assert model.config.conv1_activation == "linear"
    assert model.termination_network.config.conv1_activation == "relu"
    obs, verb, obj = _obs(3), torch.tensor([0, 1, 2]), torch.tensor([1, 4, 8])
    torch.testing.assert_close(model(obs, verb, obj).termination_logit, terminator(obs, verb, obj).termination_logit)
    torch.testing.assert_close(model(obs, verb, obj).logits, actor(obs, verb, obj).logits)


def test_hcrl_combine_subtask_writes_the_combined_file_and_refuses_a_negative_episode_count(tmp_path):
    """`hcrl combine-subtask --eval-episodes 0` records no validation (it divided by zero before); a
    negative count is refused before anything is loaded or written."""
    from hcrl_ros.agents.checkpoint import load_checkpoint, save_checkpoint
    from hcrl_ros.cli import main
    torch.manual_seed(0)
    actor = SubtaskController(SubtaskControllerConfig(pool_stride=1))
    terminator = SubtaskController(SubtaskControllerConfig(pool_stride=2))
    save_checkpoint(tmp_path / "actor.pt", actor, extra={"analogy": True})
    save_checkpoint(tmp_path / "terminator.pt", terminator, extra={"analogy": True})
    argv = ["combine-subtask", "--actions", str(tmp_path / "actor.pt"), "--termination",
            str(tmp_path / "terminator.pt"), "--out", str(tmp_path / "combined.pt")]
    with pytest.raises(SystemExit, match="--eval-episodes must be 0 .* got -1"):
        main([*argv, "--eval-episodes", "-1"])
    assert not (tmp_path / "combined.pt").exists()
    assert main([*argv, "--eval-episodes", "0"]) == 0
    combined = SubtaskController.load(tmp_path / "combined.pt")
    extra = load_checkpoint(tmp_path / "combined.pt", SubtaskController.checkpoint_kind).extra
    assert extra["validation"] is None and extra["actions"]["checkpoint"] == str(tmp_path / "actor.pt")
    obs, verb, obj = _obs(4), torch.tensor([0, 1, 2, 1]), torch.tensor([1, 4, 8, 12])
    torch.testing.assert_close(combined(obs, verb, obj).logits, actor(obs, verb, obj).logits)
    torch.testing.assert_close(combined(obs, verb, obj).termination_logit,
                               terminator(obs, verb, obj).termination_logit)
