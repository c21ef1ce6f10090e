"""RUN/report.json and RUN/report.md (docs/design.md §7): per run its command, time, steps and figures;
Tables 1 and 2, the termination signal in Test #4's lists and Figure 4 beside the paper's; learning curves.

Over several seeds a cell is the mean ± standard deviation of the seeds' values, with the paper's statistic
beside it: the mean of the best half of the seeds ((n + 1) // 2 of n; the paper's 10 of 20), each cell's
best taken by its own value (an upper bound on choosing whole runs, as the paper may have).
"""
from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

from hcrl_ros.pipeline.declaration import Run
from hcrl_ros.pipeline.runner import LOG, Plan, duration, now_iso, read_record, steps_text
from hcrl_ros.training import paper_results

SPLITS = paper_results.SPLIT_COLUMNS
FIGURE4_LENGTHS = (1, 2, 4, 6, 10, 15, 20)


def stat(values: list[float]) -> dict | None:
    """{values, mean, std (None for one value), best_half}: the seeds' figures of one cell."""
    values = [float(v) for v in values if v is not None and math.isfinite(v)]
    if not values:
        return None
    best = sorted(values, reverse=True)[: (len(values) + 1) // 2]
    return {"values": values, "mean": statistics.fmean(values),
            "std": statistics.stdev(values) if len(values) > 1 else None, "best_half": statistics.fmean(best)}


def _fmt(s: dict | None, scale: float = 1.0, digits: int = 1, unit: str = "") -> str:
    if s is None:
        return "—"
    text = f"{s['mean'] * scale:.{digits}f}"
    if s["std"] is not None:
        text += f" ± {s['std'] * scale:.{digits}f}{unit} (best half {s['best_half'] * scale:.{digits}f}{unit})"
    else:
        text += unit
    return text.replace("-", "−")


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


class _Collector:
    def __init__(self, plan: Plan):
        self.plan = plan
        self.records = {run.key: read_record(plan.directory(run)) for run in plan.runs}

    def done(self, kind: str) -> list[tuple[Run, Path]]:
        """(run, its directory) of each run that ended well of a phase whose report table is `kind`."""
        return [(run, self.plan.directory(run)) for run in self.plan.runs
                if run.phase.report.get("table") == kind and (self.records[run.key] or {}).get("status") == "done"]


def _phase_rows(c: _Collector) -> list[dict]:
    rows = []
    for run in c.plan.runs:
        record = c.records[run.key] or {}
        rows.append({
            "key": run.key, "phase": run.phase.name, "seed": run.seed, "replica": run.replica,
            "status": record.get("status", "not run"),
            "command": " ".join(["hcrl", run.phase.command, *record.get("argv", [])]) if record else None,
            "wall_s": record.get("wall_s"), "cpu_s": record.get("cpu_s"), "env_steps": record.get("env_steps"),
            "samples_per_s": record.get("samples_per_s"), "attempts": len(record.get("attempts", [])),
            "figures": record.get("figures") or {}, "timing": record.get("timing")})
    return rows


def _figures_text(figures: dict) -> str:
    """The trainer's own validation figure at its best.pt (else the first checkpoint that has one)."""
    for name in sorted(figures, key=lambda n: n != "best.pt"):
        f = figures[name]
        if "validation" in f and isinstance(f["validation"], dict):
            v = f["validation"]
            return (f"{name}: validation success {100 * v['success']:.1f}%, accuracy {100 * v['accuracy']:.1f}%"
                    + (f" (iteration {f['iteration']})" if "iteration" in f else ""))
        if "eval" in f and isinstance(f["eval"], dict):
            return (f"{name}: {f.get('eval_split', 'train')} success {100 * f['eval']['success']:.1f}%"
                    + (f" (iteration {f['iteration']})" if "iteration" in f else ""))
    return ""


def _subtask_table(c: _Collector, table: str) -> dict:
    """Table 1 or 4 (`hcrl table1` / `table4 --json`): per agent and group of subtasks (Table 1's `set`,
    Table 4's `column`), reward, success and termination accuracy over the seeds."""
    cells: dict[tuple[str, str], dict[str, list]] = {}
    paper = {}
    for run, directory in c.done(table):
        for row in (_read_json(directory / run.phase.stdout) or {}).get(table, []):
            key = (row["agent"], row.get("column") or row["set"])
            cell = cells.setdefault(key, {"reward": [], "success": [], "accuracy": []})
            for k in cell:
                cell[k].append(row[k])
            paper[key] = row.get("paper")
    return {f"{agent} / {subtasks}": {"agent": agent, "set": subtasks, **{k: stat(v) for k, v in cell.items()},
                                      "paper": paper[(agent, subtasks)]}
            for (agent, subtasks), cell in cells.items()}


def _eval_results(path: Path) -> list[dict]:
    data = _read_json(path)
    if data is None:
        return []
    return data["results"] if "results" in data else [data]


def _table2(c: _Collector) -> dict:
    """{world: {row: {split: {reward, success, paper}}}} in the order the pipeline declares the rows."""
    out: dict[str, dict[str, dict]] = {"original": {}, "forgiving": {}}
    values: dict[tuple[str, str, str], dict[str, list]] = {}
    for run, directory in c.done("table2"):
        for res in _eval_results(directory / run.phase.stdout):
            declared = run.phase.report.get("row")
            row = declared or f"{res.get('paper_row') or res['agent']} (expert)"
            paper_row = run.phase.report.get("paper_row") if declared else res.get("paper_row")
            cell = paper_results.table2(paper_row, res["world"], res["split"]) if paper_row else None
            out[res["world"]].setdefault(row, {})[res["split"]] = {"paper": cell.as_dict() if cell else None}
            v = values.setdefault((res["world"], row, res["split"]), {"reward": [], "success": []})
            v["reward"].append(res["reward"])
            v["success"].append(res["success"])
    for (world, row, split), v in values.items():
        out[world][row][split].update(reward=stat(v["reward"]), success=stat(v["success"]))
    return {world: rows for world, rows in out.items() if rows}


def _lists(c: _Collector) -> dict | None:
    seeds = [_read_json(d / run.phase.stdout) for run, d in c.done("lists")]
    seeds = [s for s in seeds if s]
    if not seeds:
        return None
    return {"split": seeds[0]["split"], "episodes": seeds[0]["episodes"],
            "missed_share": stat([s["missed"] / max(s["ends"], 1) for s in seeds]),
            "false_alarms_per_1000_steps": stat([1000 * s["false_alarms"] / max(s["steps"], 1) for s in seeds]),
            "per_seed": [{k: s[k] for k in ("ends", "missed", "false_alarms", "steps")} for s in seeds]}


def _figure4(c: _Collector) -> dict | None:
    runs = c.done("figure4")
    if not runs:
        return None
    curves: dict[str, dict[int, list[float]]] = {}
    for run, directory in runs:
        data = _read_json(directory / "figure4.json") or {}
        for label, by_length in data.items():
            for length, summary in by_length.items():
                curves.setdefault(label, {}).setdefault(int(length), []).append(summary["success"])
    first_run, first_dir = runs[0]
    return {"png": str((first_dir / "figure4.png").relative_to(c.plan.run_dir)),
            "success": {label: {str(k): stat(v) for k, v in sorted(by_length.items())}
                        for label, by_length in curves.items()}}


def _episode(c: _Collector) -> dict | None:
    runs = c.done("episode")
    if not runs:
        return None
    run, directory = runs[0]
    gif = next((o for o in run.phase.outputs if o.endswith(".gif")), None)
    return {"gif": str((directory / gif).relative_to(c.plan.run_dir)) if gif else None,
            "summary": (directory / run.phase.stdout).read_text().strip() if run.phase.stdout else ""}


def _learning_curves(c: _Collector) -> str | None:
    """RUN/curves.png: the trainers' validation / evaluation success over iterations (TensorBoard logs),
    one panel per phase, a line per seed or replica; None when no run kept a log."""
    logs: dict[str, list[tuple[str, Path]]] = {}
    for run in c.plan.runs:
        tb = c.plan.directory(run) / "tb"
        if run.phase.learned and tb.is_dir() and (c.records[run.key] or {}).get("status") == "done":
            logs.setdefault(run.phase.name, []).append((run.key, tb))
    if not logs:
        return None
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(4, len(logs))
    rows = math.ceil(len(logs) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 3 * rows), squeeze=False)
    for ax, (phase, runs) in zip(axes.flat, logs.items()):
        for key, tb in runs:
            events = EventAccumulator(str(tb), size_guidance={"scalars": 0})
            events.Reload()
            tags = [t for t in events.Tags()["scalars"] if t.endswith("success") and t.split("/")[0] in
                    ("validation", "eval")]
            for tag in tags[:1]:
                points = events.Scalars(tag)
                ax.plot([p.step for p in points], [p.value for p in points], marker=".", label=f"{key}: {tag}")
        ax.set_title(phase)
        ax.set_xlabel("iteration")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(logs):]:
        ax.axis("off")
    fig.tight_layout()
    path = c.plan.run_dir / "curves.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path.name


# ---------------------------------------------------------------------------------------------- markdown
def _pct(s, unit="%"):
    return _fmt(s, 100, 1, unit)


def _markdown(report: dict) -> str:
    lines = [f"# hcrl reproduce: scale {report['scale']}, {report['seeds']} seed(s)", "",
             f"Pipeline `{report['pipeline']}`, run directory `{report['run_dir']}`, written {report['written']} "
             f"by commit {report['code'].get('commit') or 'unknown'}"
             f"{' (with uncommitted changes)' if report['code'].get('dirty') else ''}.", "",
             f"Runs done: {report['totals']['done']} of {report['totals']['runs']}; wall-clock "
             f"{duration(report['totals']['wall_s'])} (the sum over runs), CPU {duration(report['totals']['cpu_s'])}, "
             f"{steps_text(report['totals']['env_steps'] or 0)} environment steps.", "",
             "Each cell over several seeds: mean ± standard deviation, then the mean of the best half (the paper's "
             "statistic: its 10 best of 20 runs). The paper's figure is in brackets.", ""]
    for table, title in (("table1", "Table 1 (subtask controller)"),
                         ("table4", "Table 4 (appendix B: prior knowledge through analogy)")):
        if not report.get(table):
            continue
        lines += [f"## {title}", "", "| subtasks | reward | success | termination accuracy | paper |",
                  "| --- | --- | --- | --- | --- |"]
        for cell in report[table].values():
            p = cell["paper"]
            paper = f"{p['reward']:.2f} / {p['success_pct']:.1f}% / {p['accuracy_pct']:.1f}%" if p else "—"
            lines.append(f"| {cell['set']}, {cell['agent']} | {_fmt(cell['reward'], digits=2)} | "
                         f"{_pct(cell['success'])} | {_pct(cell['accuracy'])} | {paper.replace('-', '−')} |")
        lines.append("")
    lists = report.get("lists")
    if lists:
        lines += [f"Termination signal in {lists['episodes']} lists of {lists['split']} (scripted meta "
                  f"controller): ends missed {_fmt(lists['missed_share'], 100, 2, '%')}, false alarms per 1000 "
                  f"steps {_fmt(lists['false_alarms_per_1000_steps'], 1, 2)}.", ""]
    for world, rows in (report.get("table2") or {}).items():
        lines += [f"## Table 2 (meta controller), {world} world", "",
                  "| row | " + " | ".join(paper_results.COLUMN_TITLES[s] for s in SPLITS) + " |",
                  "| --- |" + " --- |" * len(SPLITS)]
        for row, cells in rows.items():
            texts = []
            for split in SPLITS:
                cell = cells.get(split)
                if not cell or cell.get("success") is None:
                    texts.append("—")
                    continue
                p = cell["paper"]
                texts.append(f"{_fmt(cell['reward'], digits=2)} ({_pct(cell['success'])})"
                             + (f" [{p['reward']:.2f} ({p['success_pct']:.1f}%)]".replace("-", "−") if p else ""))
            lines.append(f"| {row} | " + " | ".join(texts) + " |")
        lines.append("")
    f4 = report.get("figure4")
    if f4:
        lines += ["## Figure 4", "", f"![Figure 4]({f4['png']})", "",
                  "| lists | " + " | ".join(str(k) for k in FIGURE4_LENGTHS) + " |",
                  "| --- |" + " --- |" * len(FIGURE4_LENGTHS)]
        for label, by_length in f4["success"].items():
            lines.append(f"| {label} | " + " | ".join(_pct(by_length.get(str(k))) for k in FIGURE4_LENGTHS) + " |")
        lines.append("")
    episode = report.get("episode")
    if episode:
        lines += ["## A rendered episode", "", f"![episode]({episode['gif']})", "", f"`{episode['summary']}`", ""]
    if report.get("curves"):
        lines += ["## Learning curves", "", f"![learning curves]({report['curves']})", ""]
    lines += ["## Runs", "", "Longest first. Wall-clock and CPU summed over a run's attempts (an attempt cut off "
              "with its runner: wall-clock up to its log's last line, CPU unknown); environment steps from its "
              "checkpoint; samples/s the trainer's steady rate (RUN/<run>/timing.json).", "",
              "| run | status | wall | CPU | env steps | samples/s | attempts | figures |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |"]
    for row in sorted(report["runs"], key=lambda r: -(r["wall_s"] or 0)):
        steps = steps_text(row["env_steps"]) if row["env_steps"] else ""
        rate = f"{row['samples_per_s']:,.0f}" if row["samples_per_s"] else ""
        lines.append(f"| {row['key']} | {row['status']} | {duration(row['wall_s'])} | {duration(row['cpu_s'])} | "
                     f"{steps} | {rate} | {row['attempts']} | {_figures_text(row['figures'])} |")
    lines += ["", "## Commands", "", "RUN is the run directory; each run's output is in RUN/<run>/" + LOG + ".", "",
              "```"]
    lines += [f"{row['key']}: {row['command']}" for row in report["runs"] if row["command"]]
    lines += ["```", ""]
    if report.get("shipped"):
        lines += ["## Shipped", "", f"`hcrl ship` wrote to `{report['shipped']['models']}`: "
                  + ", ".join(f"`{f}`" for f in report["shipped"]["files"]), ""]
    return "\n".join(lines)


def write_report(plan: Plan, shipped: dict | None = None) -> Path:
    """Write RUN/report.json and RUN/report.md from the run's records and its evaluations' outputs."""
    c = _Collector(plan)
    runs = _phase_rows(c)
    done = [r for r in runs if r["status"] == "done"]
    report = {
        "pipeline": str(plan.pipeline.path), "scale": plan.scale, "seeds": plan.seeds,
        "run_dir": str(plan.run_dir), "written": now_iso(), "code": plan.code,
        "totals": {"runs": len(runs), "done": len(done), "wall_s": sum(r["wall_s"] or 0 for r in runs),
                   "cpu_s": sum(r["cpu_s"] or 0 for r in runs),
                   "env_steps": sum(r["env_steps"] or 0 for r in runs)},
        "table1": _subtask_table(c, "table1"), "table4": _subtask_table(c, "table4"), "lists": _lists(c),
        "table2": _table2(c), "figure4": _figure4(c),
        "episode": _episode(c), "curves": _learning_curves(c), "runs": runs, "shipped": shipped}
    (plan.run_dir / "report.json").write_text(json.dumps(report, indent=1, default=str))
    path = plan.run_dir / "report.md"
    path.write_text(_markdown(report))
    return path
