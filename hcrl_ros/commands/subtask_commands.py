"""`hcrl train-subtask`, `hcrl train-teachers`, `hcrl combine-subtask`, `hcrl eval-subtask`, `hcrl table1`,
`hcrl table4`."""
from __future__ import annotations

import json
from pathlib import Path

from hcrl_ros.agents.subtask_controller import SubtaskController
from hcrl_ros.options import from_args
from hcrl_ros.training.paper_results import TABLE1, TABLE4
from hcrl_ros.training.run_options import SubtaskRunOptions, TeacherRunOptions
from hcrl_ros.training.subtask import evaluate_subtask, termination_in_lists, train_subtask

_PAPER_COLUMN = {"seen": "train", "unseen": "unseen"}


def train(args) -> int:
    best = train_subtask(options=from_args(SubtaskRunOptions, args))
    print(f"best checkpoint (by validation subtasks): {best}")
    return 0


def train_teachers(args) -> int:
    from hcrl_ros.training.teachers import train_teachers as run
    best = run(options=from_args(TeacherRunOptions, args))
    print(f"best checkpoint (by success on the seen subtasks): {best}")
    return 0


def _paper(analogy: bool, subtask_set: str):
    cell = TABLE1["w/ Analogy" if analogy else "w/o Analogy"].get(_PAPER_COLUMN.get(subtask_set, ""))
    return cell.as_dict() if cell else None


def _line(name, res, paper):
    ours = f"{res['reward']:6.2f}  {100 * res['success']:5.1f}%  {100 * res['accuracy']:5.1f}%"
    theirs = (f"{paper['reward']:6.2f}  {paper['success_pct']:5.1f}%  {paper['accuracy_pct']:5.1f}%"
              if paper else "     —       —       —")
    return f"{name:<14} {res['set']:<13} {ours}    {theirs}"


HEADER = (f"{'agent':<14} {'subtasks':<13} {'reward':>6}  {'success':>6}  {'accuracy':>6}    "
          "paper (reward, success, accuracy)")


def _evaluate_in_lists(model, args) -> int:
    res = termination_in_lists(model, args.lists, args.episodes, seed=args.seed)
    if args.json:
        print(json.dumps({**res, "checkpoint": str(args.checkpoint)}))
        return 0
    rate = lambda n, d: f"{100 * n / d:5.2f}%" if d else "    —"  # noqa: E731
    print(f"{args.checkpoint}: termination in {res['episodes']} lists of {res['split']} (scripted meta controller)")
    print(f"{'subtask':<22} {'ends':>6} {'missed':>7} {'':>6} {'steps':>7} {'false alarms':>12}")
    for row in sorted(res["per_subtask"], key=lambda r: -(r["missed"] + r["false_alarms"])):
        print(f"{row['subtask']:<22} {row['ends']:>6} {row['missed']:>7} {rate(row['missed'], row['ends'])} "
              f"{row['steps']:>7} {row['false_alarms']:>12}")
    print(f"{'all':<22} {res['ends']:>6} {res['missed']:>7} {rate(res['missed'], res['ends'])} "
          f"{res['steps']:>7} {res['false_alarms']:>12}")
    return 0


def evaluate(args) -> int:
    model = SubtaskController.load(args.checkpoint, map_location=args.device)
    if getattr(args, "lists", None):
        return _evaluate_in_lists(model, args)
    res = evaluate_subtask(model, args.set, args.episodes, seed=args.seed, per_subtask=args.per_subtask,
                           action_quality=args.action_quality)
    res["checkpoint"] = str(args.checkpoint)
    analogy = _trained_with_analogy(args.checkpoint)
    res["paper"] = _paper(analogy, args.set)
    if args.json:
        print(json.dumps(res))
    else:
        print(HEADER)
        print(_line("w/ Analogy" if analogy else "w/o Analogy", res, res["paper"]))
        if args.per_subtask:
            print(f"\n{'subtask':<22} {'episodes':>8} {'reward':>6} {'success':>7} {'accuracy':>8} "
                  f"{'false alarm':>11} {'missed end':>10}")
            for row in sorted(res["per_subtask"], key=lambda r: r["accuracy"]):
                print(f"{row['subtask']:<22} {row['episodes']:>8} {row['reward']:>6.2f} {100 * row['success']:>6.1f}% "
                      f"{100 * row['accuracy']:>7.1f}% {100 * row['false_alarm']:>10.1f}% {100 * row['missed_end']:>9.1f}%")
        if args.action_quality:
            q = res["action_quality"]
            print(f"\naction probability on the subtask expert's optimal actions {100 * q['optimal_mass']:.1f}%, "
                  f"on moves into a block or off the grid {100 * q['blocked_mass']:.1f}% (mean over steps); the "
                  f"latter {100 * q['detour_blocked_mass']:.1f}% on the {100 * q['detour_share']:.1f}% of steps whose "
                  f"shortest path goes round a block, {100 * q['other_blocked_mass']:.1f}% on the others; "
                  f"{100 * q['detour_episode_share']:.1f}% of the episodes meet such a step: success "
                  f"{100 * q['detour_episode_success']:.1f}% there, "
                  f"{100 * q['other_episode_success']:.1f}% in the others")
    return 0


def combine(args) -> int:
    """`hcrl combine-subtask`: one controller acting as --actions and terminating as --termination (the
    average of several)."""
    if args.eval_episodes < 0:
        raise SystemExit(f"hcrl combine-subtask: --eval-episodes must be 0 (no validation) or more, "
                         f"got {args.eval_episodes}")
    from hcrl_ros.agents.checkpoint import load_checkpoint, save_checkpoint
    from hcrl_ros.training.subtask import validate
    model = SubtaskController.with_termination_network(SubtaskController.load(args.actions),
                                                       *(SubtaskController.load(p) for p in args.termination))

    def record(path):
        extra = load_checkpoint(path, SubtaskController.checkpoint_kind).extra
        return {"checkpoint": str(path), **{k: v for k, v in extra.items() if k != "optimizer"}}
    actions, termination = record(args.actions), [record(p) for p in args.termination]
    res = validate(model, args.eval_episodes)[0] if args.eval_episodes else None
    out = save_checkpoint(args.out, model, extra={
        "actions": actions, "termination": termination[0] if len(termination) == 1 else termination,
        "validation": res, "analogy": all(r.get("analogy", True) for r in [actions, *termination])})
    print(f"wrote {out}")
    return 0


def _trained_with_analogy(path) -> bool:
    from hcrl_ros.agents.checkpoint import load_checkpoint
    return bool(load_checkpoint(path, SubtaskController.checkpoint_kind).extra.get("analogy", True))


def table1(args) -> int:
    paths = {True: Path(args.with_analogy), False: Path(args.without_analogy)}
    if args.train:
        for analogy in (True, False):
            out = Path("runs/table1") / ("analogy" if analogy else "no_analogy")
            # `hcrl table1 --train`: its --distillation-iterations and --seed, the other options' defaults
            paths[analogy] = train_subtask(options=from_args(SubtaskRunOptions, args, out_dir=str(out),
                                                             analogy=analogy))
    rows = []
    for analogy in (False, True):
        model = SubtaskController.load(paths[analogy], map_location=args.device)
        for subtask_set in ("seen", "unseen"):
            res = evaluate_subtask(model, subtask_set, args.episodes, seed=args.seed)
            res.update(agent="w/ Analogy" if analogy else "w/o Analogy", checkpoint=str(paths[analogy]),
                       paper=_paper(analogy, subtask_set))
            rows.append(res)
    return _print_table("table1", rows, args.json)


def _print_table(name: str, rows: list[dict], as_json: bool) -> int:
    """A subtask table's rows as JSON ({name: rows}) or as text beside the paper's."""
    if as_json:
        print(json.dumps({name: rows}))
    else:
        print(HEADER)
        for res in rows:
            print(_line(res["agent"], res, res["paper"]))
    return 0


def table4(args) -> int:
    """Table 4 (appendix B): the two Table 4 controllers (`hcrl train-subtask --table4`, with and without
    analogy) on the task set's Train and Unseen subtasks, beside the paper's figures."""
    from hcrl_ros.world.tasks import TABLE4_NUM_VERBS
    rows = []
    for agent, path in (("w/o Analogy", Path(args.without_analogy)), ("w/ Analogy", Path(args.with_analogy))):
        model = SubtaskController.load(path, map_location=args.device)
        if model.config.num_verbs != TABLE4_NUM_VERBS:
            raise SystemExit(f"hcrl table4: {path} has {model.config.num_verbs} verbs, a Table 4 controller "
                             f"{TABLE4_NUM_VERBS} (train one with `hcrl train-subtask --table4`)")
        for subtask_set, column in (("table4_train", "train"), ("table4_unseen", "unseen")):
            res = evaluate_subtask(model, subtask_set, args.episodes, seed=args.seed)
            res.update(agent=agent, column=column, checkpoint=str(path), paper=TABLE4[agent][column].as_dict())
            rows.append(res)
    return _print_table("table4", rows, args.json)
