"""Checkpoints: exact round trips, atomic writes, and a specific CheckpointError for each way loading can fail."""
import os

import pytest
import torch

from hcrl_ros.agents import (CheckpointError, SubtaskController, SubtaskControllerConfig, TeacherBank, TeacherNetwork,
                             load_checkpoint, save_checkpoint)
from hcrl_ros.world.objects import NUM_CHANNELS
from hcrl_ros.world.tasks import SEEN_SUBTASKS

torch.set_num_threads(1)


def _inputs(b=4):
    g = torch.Generator().manual_seed(1)
    obs = (torch.rand(b, 2 * NUM_CHANNELS, 10, 10, generator=g) < 0.2).to(torch.uint8)
    return obs, torch.randint(0, 3, (b,), generator=g), torch.randint(0, 15, (b,), generator=g)


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    model = SubtaskController(SubtaskControllerConfig(embedding_dim=32))
    path = save_checkpoint(tmp_path / "sub" / "controller.pt", model, model.config, extra={"iteration": 7})
    return model, path


def test_round_trip_reproduces_outputs_exactly(saved, tmp_path):
    model, path = saved
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-3, alpha=0.97, eps=1e-6)
    out = model(*_inputs())
    out.logits.sum().backward()
    opt.step()
    path = save_checkpoint(path, model, extra={"iteration": 8, "optimizer": opt.state_dict()})
    loaded = SubtaskController.load(path)
    for a, b in zip(model(*_inputs()), loaded(*_inputs())):
        assert torch.equal(a, b)
    ckpt = load_checkpoint(path, "subtask_controller")
    assert ckpt.extra["iteration"] == 8 and ckpt.kind == "subtask_controller" and ckpt.format_version == 1
    assert ckpt.config["embedding_dim"] == 32
    opt2 = torch.optim.RMSprop(loaded.parameters(), lr=1e-3, alpha=0.97, eps=1e-6)
    opt2.load_state_dict(ckpt.extra["optimizer"])
    # loading into an existing model of the same config
    other = SubtaskController(SubtaskControllerConfig(embedding_dim=32))
    load_checkpoint(path, "subtask_controller", model=other)
    assert torch.equal(other(*_inputs()).logits, model(*_inputs()).logits)
    assert not [p for p in os.listdir(path.parent) if p.endswith(".tmp")]   # no temporary file left behind


def test_teachers_round_trip(tmp_path):
    torch.manual_seed(0)
    t = TeacherNetwork()
    p = save_checkpoint(tmp_path / "t.pt", t)
    obs = _inputs()[0]
    assert torch.equal(TeacherNetwork.load(p)(obs).logits, t(obs).logits)
    bank = TeacherBank(subtasks=SEEN_SUBTASKS[:2])
    p = save_checkpoint(tmp_path / "bank.pt", bank, extra={"subtasks": list(bank.subtasks)})
    loaded = TeacherBank.load(p)
    v, o = torch.tensor([SEEN_SUBTASKS[0][0], SEEN_SUBTASKS[1][0]]), torch.tensor([SEEN_SUBTASKS[0][1], SEEN_SUBTASKS[1][1]])
    assert loaded.subtasks == bank.subtasks
    assert torch.equal(loaded(obs[:2], v, o).logits, bank(obs[:2], v, o).logits)


def test_saved_file_has_the_mode_open_would_give_it(saved, tmp_path):
    _, path = saved
    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    assert path.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found") as e:
        load_checkpoint(tmp_path / "nope.pt", "subtask_controller")
    assert "nope.pt" in str(e.value)


def test_corrupt_file(tmp_path):
    p = tmp_path / "garbage.pt"
    p.write_bytes(b"this is not a checkpoint at all" * 10)
    with pytest.raises(CheckpointError, match="corrupt or truncated") as e:
        load_checkpoint(p, "subtask_controller")
    assert "garbage.pt" in str(e.value)


def test_damaged_bytes_inside_a_valid_archive(saved):
    _, path = saved
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 1000] = bytes(1000)     # zero a run of tensor bytes; the zip directory stays intact
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupt checkpoint.*CRC") as e:
        load_checkpoint(path, "subtask_controller")
    assert str(path) in str(e.value)


def test_object_pickles_are_refused(tmp_path):
    p = tmp_path / "obj.pt"
    torch.save({"format_version": 1, "kind": "subtask_controller", "config": {}, "state_dict": {},
                "extra": {"cfg": SubtaskControllerConfig()}}, p)   # a dataclass, not plain data
    with pytest.raises(CheckpointError, match="objects other than tensors and primitives"):
        load_checkpoint(p, "subtask_controller")


def test_truncated_file(saved):
    _, path = saved
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated") as e:
        SubtaskController.load(path)
    assert str(path) in str(e.value)


def test_wrong_kind(saved):
    _, path = saved
    with pytest.raises(CheckpointError, match="wrong kind.*'subtask_controller'.*expected 'meta_controller'"):
        load_checkpoint(path, "meta_controller")
    with pytest.raises(CheckpointError, match="wrong kind"):
        TeacherNetwork.load(path)


def test_config_mismatch_names_the_fields(saved):
    _, path = saved
    other = SubtaskController(SubtaskControllerConfig(embedding_dim=16))
    with pytest.raises(CheckpointError, match="config mismatch.*embedding_dim: checkpoint has 32, model has 16"):
        load_checkpoint(path, "subtask_controller", model=other)


def test_a_field_the_checkpoint_predates_counts_as_its_default(saved, tmp_path):
    model, path = saved
    ckpt = load_checkpoint(path, "subtask_controller")
    older = {k: v for k, v in ckpt.config.items() if k != "pool_stride"}   # written before the field existed
    path2 = save_checkpoint(tmp_path / "older.pt", model, older)
    SubtaskController.load(path2)                                            # default 2: loads
    with pytest.raises(CheckpointError, match="pool_stride: checkpoint has 2, model has 1"):
        load_checkpoint(path2, "subtask_controller",
                        model=SubtaskController(SubtaskControllerConfig(embedding_dim=32, pool_stride=1)))


def test_shape_mismatch_and_missing_keys(saved, tmp_path):
    model, _ = saved
    sd = model.state_dict()
    # same config recorded, but a tensor of the wrong shape and one tensor missing
    bad = {k: v for k, v in sd.items() if k != "value_head.bias"}
    bad["policy_head.weight"] = torch.zeros(5, 256)
    p = tmp_path / "bad.pt"
    torch.save({"format_version": 1, "kind": "subtask_controller", "config": model.config.to_dict(),
                "state_dict": bad, "extra": {}}, p)
    with pytest.raises(CheckpointError) as e:
        SubtaskController.load(p)
    msg = str(e.value)
    assert "missing keys value_head.bias" in msg
    assert "shape mismatch policy_head.weight: checkpoint (5, 256), model (13, 256)" in msg
    # without a config check (e.g. a model without .config), shape mismatches are still caught
    ckpt = load_checkpoint(p, "subtask_controller")
    with pytest.raises(CheckpointError, match="shape mismatch"):
        ckpt.load_into(SubtaskController(model.config), check_config=False)


def test_not_a_checkpoint_and_unknown_config_field(tmp_path):
    p = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(3)}, p)
    with pytest.raises(CheckpointError, match="missing key"):
        load_checkpoint(p, "subtask_controller")
    torch.save([1, 2, 3], p)
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_checkpoint(p, None)
    torch.save({"format_version": 1, "kind": "subtask_controller", "config": {"embeding_dim": 4},
                "state_dict": {}, "extra": {}}, p)
    with pytest.raises(CheckpointError, match="stored config does not fit.*embeding_dim"):
        SubtaskController.load(p)
    torch.save({"format_version": 99, "kind": "subtask_controller", "config": {}, "state_dict": {}}, p)
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(p, "subtask_controller")


def test_failed_write_keeps_the_old_file(saved, monkeypatch):
    model, path = saved
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, model)
    assert path.read_bytes() == before
    assert not [p for p in os.listdir(path.parent) if p.endswith(".tmp")]


def test_ship_halves_the_file_drops_training_state_and_keeps_outputs(saved, tmp_path):
    from hcrl_ros.agents.meta_controller import MetaController
    from hcrl_ros.training.ship import ship_checkpoint

    model, _ = saved
    src = save_checkpoint(tmp_path / "run" / "latest.pt", model, model.config,
                          extra={"iteration": 9, "optimizer": {"state": {}}, "best_score": 1.0})
    dst = ship_checkpoint(src, tmp_path / "models" / "sub.pt")
    assert dst.stat().st_size < 0.6 * src.stat().st_size
    shipped = load_checkpoint(dst, "subtask_controller")
    assert shipped.extra["iteration"] == 9 and "optimizer" not in shipped.extra and "best_score" not in shipped.extra
    loaded = SubtaskController.load(dst)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    obs, verb, obj = _inputs()
    with torch.no_grad():
        torch.testing.assert_close(loaded(obs, verb, obj).logits, model(obs, verb, obj).logits, rtol=0, atol=2e-2)

    meta = MetaController()
    meta_src = save_checkpoint(tmp_path / "meta.pt", meta, extra={"subtask_checkpoint": "/somewhere/run/best.pt"})
    meta_dst = ship_checkpoint(meta_src, tmp_path / "models" / "meta.pt", subtask_checkpoint="models/sub.pt")
    assert load_checkpoint(meta_dst, "meta_controller").extra["subtask_checkpoint"] == "models/sub.pt"
    with pytest.raises(CheckpointError, match="cannot ship"):
        ship_checkpoint(save_checkpoint(tmp_path / "t.pt", TeacherNetwork()), tmp_path / "x.pt")
