"""Appendix B / Table 4: the opt-in `Interact with X` task set, its analogy mask, its training and `hcrl table4`."""
import numpy as np
import pytest

from hcrl_ros.world.experts import subtask_expert
from hcrl_ros.world.objects import NUM_OBJECTS, NUM_VERBS, OBJECT_ID, OBJECTS, PICK_UP, TRANSFORM, VERBS
from hcrl_ros.world.tasks import (
    ALL_SUBTASKS, INTERACT, INTERACT_GROUPS, TABLE4_SUBTASK_SETS, same_interact_group, subtask_name, world_verb,
)
from hcrl_ros.world.world import AskedSubtaskWorld, WorldConfig, subtask_done

A, B = (np.array([OBJECT_ID[o] for o in INTERACT_GROUPS[g]]) for g in "AB")


def test_the_default_world_keeps_three_verbs():
    assert VERBS == ("visit", "pick_up", "transform") and NUM_VERBS == 3 and INTERACT == 3
    assert len(ALL_SUBTASKS) == 45


def test_groups_split_the_fifteen_objects():
    assert sorted(A.tolist() + B.tolist()) == list(range(NUM_OBJECTS))
    assert {"cow", "pig", "tree", "rock", "duck", "box", "enemy"} == set(INTERACT_GROUPS["B"])


def test_interact_is_done_by_pick_up_in_group_a_and_by_transform_in_group_b_not_the_other_way():
    objs = np.arange(NUM_OBJECTS)
    interact = np.full(NUM_OBJECTS, INTERACT)
    none = np.full(NUM_OBJECTS, -1)
    picked = subtask_done(interact, objs, none, objs, none)       # the step picked up the target
    transformed = subtask_done(interact, objs, none, none, objs)  # the step transformed it
    visited = subtask_done(interact, objs, objs, none, none)
    assert picked[A].all() and not picked[B].any()
    assert transformed[B].all() and not transformed[A].any()
    assert not visited.any()
    assert (world_verb(interact, objs)[A] == PICK_UP).all() and (world_verb(interact, objs)[B] == TRANSFORM).all()
    # the original verbs are unchanged
    for v in range(NUM_VERBS):
        assert (world_verb(np.full(NUM_OBJECTS, v), objs) == v).all()


def test_table4_sets_train_on_all_original_subtasks_and_half_of_each_groups_interact():
    train, unseen = (set(TABLE4_SUBTASK_SETS[k]) for k in ("table4_train", "table4_unseen"))
    assert set(ALL_SUBTASKS) <= train and not train & unseen
    assert {o for v, o in unseen} | {o for v, o in train if v == INTERACT} == set(range(NUM_OBJECTS))
    for group in (A, B):
        seen = [o for o in group if (INTERACT, o) in train]
        assert len(seen) == -(-len(group) // 2) and len(seen) < len(group)
    assert set(TABLE4_SUBTASK_SETS["table4_all"]) == train | unseen
    assert subtask_name(INTERACT, OBJECT_ID["cow"]) == "[interact, cow]"


def test_asked_world_asks_interact_runs_its_groups_verb_and_the_expert_solves_it():
    world = AskedSubtaskWorld(64, "table4_unseen", WorldConfig(map_sizes=(6,)), seed=3)
    obs = world.reset().copy()
    verb, obj = world.current_subtask()
    assert (verb == INTERACT).all()
    assert (world.world.current_subtask()[0] == world_verb(verb, obj)).all()
    ended, succeeded = 0, 0
    for _ in range(60):
        verb, obj = world.current_subtask()
        action, _ = subtask_expert(obs, verb, obj)
        obs, _, done, info = world.step(action)
        obs = obs.copy()
        ended += int(done.sum())
        succeeded += int(info.success[done].sum())
        assert (info.subtask_done(verb, obj) == info.success).all()  # the oracle agrees with the world
    assert ended > 64 and succeeded / ended > 0.95


def test_asked_world_draws_both_askings_of_a_shared_run_subtask():
    world = AskedSubtaskWorld(4000, "table4_train", WorldConfig(map_sizes=(5,)), seed=0)
    world.reset()
    verb, obj = world.current_subtask()
    candy = obj == OBJECT_ID["candy"]
    # [pick_up, candy] and [interact, candy] run alike: each asked about as often
    n_pick, n_interact = int((candy & (verb == PICK_UP)).sum()), int((candy & (verb == INTERACT)).sum())
    assert n_pick > 30 and n_interact > 30 and abs(n_pick - n_interact) < 0.5 * (n_pick + n_interact)
    assert not (verb == INTERACT)[np.isin(obj, [OBJECT_ID[o] for o in ("diamond", "pig")])].any()  # unseen ones


def test_asked_world_names_an_unknown_set():
    with pytest.raises(ValueError, match="unknown task set 'seen'"):
        AskedSubtaskWorld(2, "seen")


def test_analogy_mask_asserts_parallelograms_within_a_group_only():
    from hcrl_ros.agents.analogy import AnalogyRegularizer
    reg = AnalogyRegularizer(subtasks=TABLE4_SUBTASK_SETS["table4_all"], allow=same_interact_group)
    quads = reg.subtasks[reg.sim_table]                     # [N, 4, (verb, object)]
    groups = np.isin(quads[..., 1], A)
    assert (groups.all(1) | ~groups.any(1)).all()           # every parallelogram's objects in one group
    assert groups.all(1).any() and (~groups.any(1)).any()
    # [interact, X] : [pick_up, X] :: [interact, Y] : [pick_up, Y] is asserted for X, Y in A ...
    i, p = INTERACT, PICK_UP
    corners = {tuple(map(tuple, q)) for q in quads}
    x, y, z = OBJECT_ID["candy"], OBJECT_ID["diamond"], OBJECT_ID["pig"]
    assert ((i, x), (p, x), (i, y), (p, y)) in corners
    # ... never across the groups
    assert ((i, x), (p, x), (i, z), (p, z)) not in corners
    full = AnalogyRegularizer(subtasks=TABLE4_SUBTASK_SETS["table4_all"])
    assert len(full.sim_table) > len(reg.sim_table)
    assert OBJECTS[x] in INTERACT_GROUPS["A"] and OBJECTS[z] in INTERACT_GROUPS["B"]


@pytest.fixture(scope="module")
def tiny_table4(tmp_path_factory):
    """A tiny 4-verb controller after a few Table 4 distillation iterations with analogy, and one without."""
    import torch
    from dataclasses import replace
    from hcrl_ros.agents.checkpoint import save_checkpoint
    from hcrl_ros.agents.subtask_controller import SubtaskController
    from hcrl_ros.training.subtask import SubtaskRunOptions, train_subtask
    from test_training import SMALL, TINY
    root = tmp_path_factory.mktemp("table4")
    torch.manual_seed(0)
    init = SubtaskController(replace(TINY, num_verbs=4))
    save_checkpoint(root / "init.pt", init, init.config)
    runs = {}
    for analogy in (True, False):
        runs[analogy] = train_subtask(SMALL, SubtaskRunOptions(
            out_dir=str(root / f"run_{analogy}"), table4=True, analogy=analogy, init_checkpoint=str(root / "init.pt"),
            distillation_iterations=4, actor_critic_iterations=0, num_envs=32, eval_every=10_000, eval_episodes=8,
            checkpoint_every=10_000, log=False, analogy_pretrain_steps=20))
    return root, runs


def test_table4_training_runs_and_records_its_task_set(tiny_table4):
    from hcrl_ros.agents.checkpoint import load_checkpoint
    _, runs = tiny_table4
    for analogy, best in runs.items():
        ckpt = load_checkpoint(best, "subtask_controller")
        assert ckpt.extra["table4"] is True and ckpt.extra["analogy"] is analogy
        assert ckpt.config["num_verbs"] == 4
        assert ckpt.extra["validation"]["set"] == "table4_train"  # its unseen subtasks never pick the model


def test_table4_training_widens_a_three_verb_controller_and_refuses_other_counts(tmp_path):
    """A 3-verb controller (Table 1's) starts a Table 4 run with an `interact` row at the mean of pick up's and
    transform's; what it learned for the original verbs is copied. Another verb count is refused."""
    import torch
    from dataclasses import replace
    from hcrl_ros.agents.checkpoint import load_checkpoint, save_checkpoint
    from hcrl_ros.agents.subtask_controller import SubtaskController
    from hcrl_ros.training.subtask import SubtaskRunOptions, train_subtask
    from test_training import SMALL, TINY
    torch.manual_seed(0)
    three = SubtaskController(replace(TINY, separate_termination=True))
    save_checkpoint(tmp_path / "three.pt", three, three.config)
    widened = SubtaskController.with_verbs(three, [(PICK_UP, TRANSFORM)])
    for old, new in ((three.verb_embedding, widened.verb_embedding),
                     (three.termination_network.verb_embedding, widened.termination_network.verb_embedding)):
        assert new.shape[0] == 4 and torch.equal(new[:3], old)
        assert torch.allclose(new[3], (old[PICK_UP] + old[TRANSFORM]) / 2)
    obs, verb, target = torch.rand(5, 36, 10, 10), torch.tensor([0, 1, 2, 1, 0]), torch.arange(5)
    with torch.no_grad():
        a, b = three(obs, verb, target), widened(obs, verb, target)
    assert torch.allclose(a.logits, b.logits) and torch.allclose(a.termination_logit, b.termination_logit)
    best = train_subtask(SMALL, SubtaskRunOptions(
        out_dir=str(tmp_path / "run"), table4=True, init_checkpoint=str(tmp_path / "three.pt"),
        distillation_iterations=2, actor_critic_iterations=0, num_envs=16, eval_every=10_000, eval_episodes=4,
        checkpoint_every=10_000, log=False))
    ckpt = load_checkpoint(best, "subtask_controller")
    assert ckpt.config["num_verbs"] == 4 and ckpt.extra["widened_to_verbs"] == 4
    with pytest.raises(ValueError, match="start from verbs 0-2"):
        SubtaskController.with_verbs(three, [(3,)])
    save_checkpoint(tmp_path / "five.pt", SubtaskController(replace(TINY, num_verbs=5)), replace(TINY, num_verbs=5))
    with pytest.raises(ValueError, match="table4 needs a controller of 4 verbs"):
        train_subtask(options=SubtaskRunOptions(out_dir=str(tmp_path / "run5"), table4=True, log=False,
                                                init_checkpoint=str(tmp_path / "five.pt")))


def test_hcrl_table4_evaluates_train_and_unseen_beside_the_paper(tiny_table4, capsys):
    import json
    from hcrl_ros.cli import main
    _, runs = tiny_table4
    args = ["table4", "--with-analogy", str(runs[True]), "--without-analogy", str(runs[False]), "--episodes", "12"]
    assert main([*args, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["table4"]
    assert [(r["agent"], r["set"]) for r in rows] == [
        ("w/o Analogy", "table4_train"), ("w/o Analogy", "table4_unseen"),
        ("w/ Analogy", "table4_train"), ("w/ Analogy", "table4_unseen")]
    assert all(r["episodes"] == 12 and 0 <= r["success"] <= 1 and 0 <= r["accuracy"] <= 1 for r in rows)
    assert rows[1]["paper"]["success_pct"] == 42.1 and rows[3]["paper"]["accuracy_pct"] == 99.6
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "table4_unseen" in text and "-3.23" in text


def test_hcrl_table4_names_a_three_verb_checkpoint(tiny_table4, tmp_path):
    from hcrl_ros.agents.checkpoint import save_checkpoint
    from hcrl_ros.agents.subtask_controller import SubtaskController
    from hcrl_ros.cli import main
    from test_training import TINY
    _, runs = tiny_table4
    save_checkpoint(tmp_path / "three.pt", SubtaskController(TINY), TINY)
    with pytest.raises(SystemExit, match="has 3 verbs"):
        main(["table4", "--with-analogy", str(runs[True]), "--without-analogy", str(tmp_path / "three.pt")])
    from hcrl_ros.training.subtask import evaluate_subtask
    with pytest.raises(ValueError, match="asks the verb `interact`"):
        evaluate_subtask(SubtaskController(TINY), "table4_unseen", episodes=4)
