"""`--device`: where the networks run. Its names and their refusal (hcrl_ros/device.py), every trainer on
the device recording it in run.json and its checkpoints, the evaluation commands on it, `--device cuda`
refused with exit status 2 where torch sees no CUDA, and checkpoints loaded onto another device. The runs on
a device take the CPU here, and CUDA too on a machine that has it (skipped elsewhere)."""
from __future__ import annotations

import json

import pytest
import torch

from hcrl_ros.agents.config import SubtaskTrainingConfig
from hcrl_ros.cli import command_flags, main
from hcrl_ros.command_table import INFERENCE_COMMANDS
from hcrl_ros.device import DeviceError, resolve_device

SMALL = SubtaskTrainingConfig(curriculum_map_sizes=(5,), object_density=(0.1, 0.3))
TRAINERS = ("train-subtask", "train-teachers", "train-meta", "train-flat", "train-offline")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


@no_cuda
def test_auto_is_the_cpu_without_cuda_and_says_why():
    assert resolve_device("auto") == (torch.device("cpu"), "auto: no CUDA device visible to torch, using the CPU")
    assert resolve_device("cpu") == (torch.device("cpu"), "asked for")


@no_cuda
@pytest.mark.parametrize("name", ["cuda", "cuda:0", "CUDA:1"])
def test_cuda_is_refused_without_cuda(name):
    with pytest.raises(DeviceError, match="no CUDA device visible to torch on this machine"):
        resolve_device(name)


@pytest.mark.parametrize("name", ["gpu", "cuda:", "cuda:x", "cpu:1", "auto:0", "", "cuda:0:1"])
def test_a_name_that_is_no_device_is_refused(name):
    with pytest.raises(DeviceError, match=r"expected auto \(CUDA when torch sees it, else the CPU\), cpu, cuda"):
        resolve_device(name)


def test_cuda_devices_as_torch_counts_them(monkeypatch):
    """Two CUDA devices (as torch would report them): auto and cuda pick the first, cuda:1 the second, cuda:2
    is beyond the count."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda i=0: f"Card {i}")
    assert resolve_device("auto") == (torch.device("cuda", 0),
                                      "auto: 2 CUDA device(s) visible to torch, using cuda:0 (Card 0)")
    assert resolve_device("cuda") == (torch.device("cuda", 0), "asked for (Card 0)")
    assert resolve_device("cuda:1") == (torch.device("cuda", 1), "asked for (Card 1)")
    with pytest.raises(DeviceError, match=r"torch sees 2 CUDA device\(s\) \(cuda:0 to cuda:1\)"):
        resolve_device("cuda:2")


@pytest.mark.parametrize("name", [*TRAINERS, *INFERENCE_COMMANDS])
def test_every_trainer_and_evaluation_command_takes_device(name):
    assert command_flags(name)["--device"] is True


@no_cuda
@pytest.mark.parametrize("argv", [
    ["train-subtask", "--device", "cuda"],
    ["train-offline", "--bags", "nowhere", "--device", "cuda:1"],
    ["eval", "--agent", "hierarchical", "--checkpoint", "models/meta_controller.pt", "--device", "cuda"],
    ["eval-subtask", "--checkpoint", "models/subtask_controller.pt", "--device", "cuda"],
])
def test_cuda_without_cuda_is_one_line_on_stderr_and_exit_2(argv, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if argv[0].startswith("train"):
        argv = [*argv, "--out", str(tmp_path / "run")]
    assert main(argv) == 2
    said = capsys.readouterr()
    assert said.out == "" and said.err.count("\n") == 1, said
    assert said.err.startswith(f"hcrl {argv[0]}: device {argv[argv.index('--device') + 1]!r}: no CUDA device "
                               "visible to torch on this machine"), said.err
    assert not (tmp_path / "run").exists()


@no_cuda
def test_an_evaluation_of_the_experts_alone_runs_no_network_and_leaves_the_device(capsys):
    assert main(["eval", "--agent", "near-optimal", "--episodes", "2", "--json", "--no-progress",
                 "--device", "cuda"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 2


def test_a_malformed_device_is_exit_2(capsys):
    assert main(["train-meta", "--device", "gpu"]) == 2
    assert "hcrl train-meta: device 'gpu': expected auto" in capsys.readouterr().err


def _check_run(capsys, run, device: str) -> None:
    """The run's first printed line names the device `device` resolves to (and why); run.json and every
    checkpoint of the run record it; the checkpoints load on the CPU whatever device wrote them."""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.device import describe_device
    resolved, reason = resolve_device(device)
    assert capsys.readouterr().out.splitlines()[0] == describe_device(resolved, reason)
    assert json.loads((run / "run.json").read_text())["options"]["device"] == str(resolved)
    for name in ("best.pt", "latest.pt"):
        ckpt = load_checkpoint(run / name, None, map_location="cpu")
        assert ckpt.extra["device"] == str(resolved), name
        assert {t.device for t in ckpt.state_dict.values()} == {torch.device("cpu")}


# Each trainer on the CPU here; on a machine with CUDA, on it too (and `auto` means it).
ON_DEVICES = ["cpu", "auto", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                                         reason="no CUDA device"))]


@pytest.mark.parametrize("device", ON_DEVICES)
def test_subtask_trainer_runs_on_the_device_and_records_it(device, tmp_path, capsys):
    """Distillation, then actor-critic with a share of instruction-list rows."""
    from hcrl_ros.training.run_options import SubtaskRunOptions
    from hcrl_ros.training.subtask import train_subtask
    train_subtask(SMALL, SubtaskRunOptions(
        out_dir=str(tmp_path / "run"), device=device, distillation_iterations=2, actor_critic_iterations=2,
        num_envs=16, eval_every=4, eval_episodes=4, checkpoint_every=2, pool_stride=2, analogy_pretrain_steps=0,
        actor_critic_list_share=0.25, log=False))
    _check_run(capsys, tmp_path / "run", device)


@no_cuda
def test_auto_is_the_cpu_in_the_run_s_first_line(tmp_path, capsys):
    from hcrl_ros.training.run_options import TeacherRunOptions
    from hcrl_ros.training.teachers import train_teachers
    from hcrl_ros.world.tasks import SEEN_SUBTASKS
    train_teachers(SMALL, TeacherRunOptions(
        out_dir=str(tmp_path / "teachers"), subtasks=tuple(SEEN_SUBTASKS[:2]), iterations=1, num_envs=8,
        eval_every=0, checkpoint_every=1, log=False))
    first = capsys.readouterr().out.splitlines()[0]
    assert first == "device cpu (auto: no CUDA device visible to torch, using the CPU)"


@pytest.mark.parametrize("device", ON_DEVICES[::2])
def test_teachers_meta_and_flat_trainers_run_on_the_device_and_record_it(device, tmp_path, capsys):
    """The teachers (then a student distilled from them), the meta controller (hard and soft: imitation, then
    actor-critic) and the flat baseline (its three phases)."""
    from hcrl_ros.training.flat import train_flat
    from hcrl_ros.training.meta import MetaTrainingConfig, train_meta
    from hcrl_ros.training.run_options import FlatRunOptions, MetaRunOptions, SubtaskRunOptions, TeacherRunOptions
    from hcrl_ros.training.subtask import train_subtask
    from hcrl_ros.training.teachers import train_teachers

    train_teachers(SMALL, TeacherRunOptions(
        out_dir=str(tmp_path / "teachers"), device=device, iterations=2, num_envs=32, eval_every=2, eval_episodes=4,
        checkpoint_every=2, log=False))
    _check_run(capsys, tmp_path / "teachers", device)
    train_subtask(SMALL, SubtaskRunOptions(
        out_dir=str(tmp_path / "student"), device=device, distillation_iterations=2, actor_critic_iterations=0,
        num_envs=16, eval_every=2, eval_episodes=4, checkpoint_every=2, pool_stride=2, analogy_pretrain_steps=0,
        teacher_checkpoint=str(tmp_path / "teachers" / "latest.pt"), log=False))
    _check_run(capsys, tmp_path / "student", device)
    cfg = MetaTrainingConfig(value_warmup_iterations=1, teacher_drive_iterations=2)
    for scheme in ("hard", "soft"):
        train_meta(cfg, MetaRunOptions(
            out_dir=str(tmp_path / scheme), device=device, update_scheme=scheme, imitation_iterations=2, num_envs=8,
            actor_critic_iterations=2, actor_critic_num_envs=8, actor_critic_rollout_steps=2, eval_every=4,
            eval_episodes=2, checkpoint_every=2, analogy_pretrain_steps=5, log=False))
        _check_run(capsys, tmp_path / scheme, device)
    train_flat(MetaTrainingConfig(curriculum_map_sizes=(5,), teacher_drive_iterations=2), FlatRunOptions(
        out_dir=str(tmp_path / "flat"), device=device, pretrain_iterations=1, imitation_iterations=1,
        actor_critic_iterations=1, num_envs=8, eval_every=3, eval_episodes=2, checkpoint_every=3, pool_stride=2,
        log=False))
    _check_run(capsys, tmp_path / "flat", device)


def test_a_checkpoint_loads_onto_a_device_of_its_map_location(tmp_path):
    """Saved from a model on one device (here the CPU, the only one), loaded with map_location onto another:
    the tensors are where map_location puts them, and a loaded model moved with .to() gives the same outputs."""
    from hcrl_ros.agents.checkpoint import load_checkpoint, save_checkpoint
    from hcrl_ros.agents.meta_controller import MetaController
    from hcrl_ros.agents.subtask_controller import SubtaskController
    from hcrl_ros.world.world import BatchedWorld, WorldConfig

    torch.manual_seed(0)
    model = SubtaskController().to("cpu")
    save_checkpoint(tmp_path / "subtask.pt", model)
    target = torch.device("cpu")
    ckpt = load_checkpoint(tmp_path / "subtask.pt", "subtask_controller", map_location=target)
    assert {t.device for t in ckpt.state_dict.values()} == {target}
    loaded = SubtaskController.load(tmp_path / "subtask.pt", map_location=target)
    assert {p.device for p in loaded.parameters()} == {target}
    obs = torch.from_numpy(BatchedWorld(4, WorldConfig(split="train"), seed=0).reset().copy())
    verb, target_object = torch.tensor([0, 1, 2, 0]), torch.tensor([3, 4, 5, 6])
    with torch.no_grad():
        assert torch.equal(model((obs, obs), verb, target_object).logits,
                           loaded.to(target)((obs.to(target), obs.to(target)), verb, target_object).logits)
    # A model built elsewhere takes the weights of a file mapped to any device (load_state_dict copies across).
    meta = MetaController()
    save_checkpoint(tmp_path / "meta.pt", meta)
    elsewhere = MetaController().to(target)
    load_checkpoint(tmp_path / "meta.pt", "meta_controller", elsewhere, map_location="cpu")
    assert all(torch.equal(a, b) for a, b in zip(meta.state_dict().values(), elsewhere.state_dict().values()))


@no_cuda
def test_eval_on_the_cpu_device_gives_the_figures_of_the_default(capsys):
    """`hcrl eval --device cpu` and `auto` (the CPU here) give the same figures: the networks run where they did."""
    argv = ["eval", "--agent", "hierarchical", "--checkpoint", "models/meta_controller.pt", "--episodes", "6",
            "--seed", "3", "--json", "--no-progress"]
    results = []
    for device in ("cpu", "auto"):
        assert main([*argv, "--device", device]) == 0
        result = json.loads(capsys.readouterr().out)
        results.append({k: result[k] for k in ("reward", "success", "steps")})
    assert results[0] == results[1]


@pytest.mark.parametrize("device", ON_DEVICES[::2])
def test_the_evaluation_commands_run_their_networks_on_the_device(device, tmp_path, capsys):
    for argv in (["eval", "--agent", "hierarchical", "--checkpoint", "models/meta_controller.pt", "--episodes", "6",
                  "--json", "--no-progress"],
                 ["eval", "--agent", "flat", "--checkpoint", "models/flat_controller.pt", "--episodes", "4", "--json",
                  "--no-progress"],
                 ["eval", "--agent", "near-optimal-meta", "--checkpoint", "models/subtask_controller.pt",
                  "--episodes", "4", "--json", "--no-progress"],
                 ["eval-subtask", "--checkpoint", "models/subtask_controller.pt", "--episodes", "20", "--json"]):
        assert main([*argv, "--seed", "3", "--device", device]) == 0, argv
        assert 0 <= json.loads(capsys.readouterr().out)["success"] <= 1, argv
    assert main(["diagnose-meta", "--checkpoint", "models/meta_controller.pt", "--episodes", "4",
                 "--device", device]) == 0
    assert main(["render", "--agent", "hierarchical", "--checkpoint", "models/meta_controller.pt", "--max-steps",
                 "3", "--out", str(tmp_path / "episode.gif"), "--device", device]) == 0
    assert (tmp_path / "episode.gif").exists()


def test_off_the_cpu_the_networks_run_fp32_and_bf16_is_refused(monkeypatch, capsys):
    """The bf16 autocast is the CPU's: on CUDA (as torch would report one) auto is fp32, and bf16 is refused
    with exit status 2 before anything runs."""
    from hcrl_ros.precision import describe_precision, resolve_precision
    assert resolve_precision("auto", "cuda") == resolve_precision("fp32", "cuda") == "fp32"
    assert describe_precision("auto", "cuda") == \
        "precision fp32 (auto: the networks are on cuda, the bf16 autocast is the CPU's)"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda i=0: "Card")
    assert main(["train-subtask", "--device", "cuda", "--precision", "bf16"]) == 2
    assert capsys.readouterr().err == ("hcrl train-subtask: precision 'bf16' is the CPU's bf16 autocast; on cuda "
                                       "the networks run fp32 (--precision fp32 or auto)\n")
