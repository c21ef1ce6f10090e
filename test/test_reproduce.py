"""`hcrl reproduce` (hcrl_ros/pipeline/, pipelines/reproduce.toml): the declared chain as the model card
records it, the digest that decides what is done, and real runs of the real commands — a toy run cut off
with SIGKILL, continued, then skipped; independent phases on two Ray workers; and (-m slow) the whole
pipeline at the smoke scale, shipped into a temporary models/ directory."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hcrl_ros.pipeline.declaration import PipelineError, Run, expand, load_pipeline, resolve
from hcrl_ros.pipeline.runner import DONE, FRESH, RESTART, RESUME, SUPERSEDED, WAITING, Plan, digest_of

ROOT = Path(__file__).resolve().parents[1]


def hcrl(*argv, timeout=600, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hcrl_ros.cli", *map(str, argv)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, **kw)


def _phase_run(plan: Plan, key: str) -> Run:
    return next(r for r in plan.runs if r.key == key)


# ---------------------------------------------------------------------------------------------- declaration
def test_the_declared_chain_is_the_model_cards():
    """The paper scale's command lines are the ones models/README.md and docs/experiments.md record."""
    plan = Plan(load_pipeline(), "paper", 1, "RUN")
    argv = {r.key: " ".join(resolve(plan.pipeline, r, "paper", "RUN")[0]) for r in plan.runs}
    assert argv["subtask_policy_s0"] == ("--out RUN/subtask_policy_s0 --distillation-iterations 3000 "
                                         "--actor-critic-iterations 1000 --eval-every 250 --seed 0")
    assert "--pool-stride 2 --conv1-activation relu --distillation-iterations 7000" in argv["termination_s2_s0"]
    for k in range(4):   # the four list fine-tunes of seeds 0-3, averaged by the combine that follows
        assert argv[f"termination_lists_s0_{k}"].endswith(
            "--termination-only --termination-list-share 0.5 --termination-positive-weight 5 --lr 3e-4 "
            f"--distillation-iterations 600 --actor-critic-iterations 0 --seed {k}")
    assert argv["subtask_controller_s0"] == (
        "--actions RUN/termination_single_s0/best.pt --termination " +
        " ".join(f"RUN/termination_lists_s0_{k}/latest.pt" for k in range(4)) +
        " --out RUN/subtask_controller_s0/subtask_controller.pt")
    assert "--scheme hard --imitation-iterations 2800 --subtask-checkpoint RUN/subtask_controller_s0/" \
           "subtask_controller.pt --seed 0" in argv["meta_hard_s0"]
    assert "--init RUN/meta_hard_s0/latest.pt --imitation-iterations 0 --actor-critic-iterations 400 " \
        in argv["meta_hard_ac_s0"] and "--select-metric reward" in argv["meta_hard_ac_s0"]
    assert "RUN/meta_hard_ac_s0/best.pt" in argv["table2_hard_ac_s0"]
    for name, scheme in (("meta_hard_400", "hard"), ("meta_no_ta", "none")):
        assert f"--scheme {scheme} --imitation-iterations 400 --max-objects-per-type 2 --select-split train" \
               in argv[f"{name}_s0"]
    assert "--scheme soft --imitation-iterations 1000 --max-objects-per-type 2 --select-split train --eval-every 50 " \
           "--eval-episodes 200" in argv["meta_soft_s0"]
    assert "--scheme none --no-analogy" in argv["meta_plain_s0"] and "no_analogy_s0/best.pt" in argv["meta_plain_s0"]
    assert "--pretrain-iterations 800 --imitation-iterations 1000 --max-objects-per-type 2 " in argv["flat_s0"] \
        and "--conv1-activation" not in argv["flat_s0"]   # train-flat's default: linear
    assert "flat_s0/best.pt --pretrain-iterations 0 --imitation-iterations 1000 " in argv["flat_dagger_s0"] \
        and "--lr 3e-4 --teacher-share-floor 0.25" in argv["flat_dagger_s0"]
    assert "flat_dagger_s0/best.pt --pretrain-iterations 0 --imitation-iterations 400 " in argv["flat_low_lr_s0"] \
        and "--lr 1.5e-4 --teacher-share-floor 0.25" in argv["flat_low_lr_s0"]
    assert "flat_low_lr_s0/best.pt" in argv["table2_flat_s0"]
    assert "--episodes 4000 --json" in argv["table1_s0"]
    for group in ("table4_analogy", "table4_no_analogy"):
        assert "--table4 " in argv[f"{group}_s0"] and "--num-envs 256 --distillation-iterations 4500 " \
            in argv[f"{group}_s0"] and "--pool-stride" not in argv[f"{group}_s0"]   # train-subtask's default: 1
    for group in ("table4_analogy", "table4_no_analogy"):
        assert f"--init RUN/{group}_s0/best.pt --distillation-iterations 0 --actor-critic-iterations 1500 " \
            in argv[f"{group}_ac_s0"]
    for group in ("table4_analogy", "table4_no_analogy"):
        assert f"--init RUN/{group}_ac_s0/best.pt --distillation-iterations 0 --actor-critic-iterations 1200 " \
            "--max-block-density 0.3 " in argv[f"{group}_dense_s0"]
    assert "RUN/table4_analogy_dense_s0/best.pt --without-analogy RUN/table4_no_analogy_dense_s0/best.pt" \
        in argv["table4_s0"]
    # Seeds: the learned phases and what reads them run per seed; the experts' evaluation once.
    two = expand(plan.pipeline, 2)
    assert len(two) == 2 * len(plan.runs) - 1
    assert [r.training_seed for r in two if r.phase.name == "termination_lists"] == [0, 1, 2, 3, 4, 5, 6, 7]
    assert {p.file for p in plan.pipeline.ship} == {p.name for p in (ROOT / "models").glob("*.pt")}


def test_dry_run_prints_the_plan_and_refuses_bad_input(tmp_path):
    res = hcrl("reproduce", "--dry-run", "--scale", "paper", "--run-dir", tmp_path / "run", timeout=120)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert re.search(r"^  subtask_policy_s0 +to run +hcrl train-subtask --out \S+/run/subtask_policy_s0 "
                     r"--distillation-iterations 3000 ", res.stdout, re.M), res.stdout
    assert re.search(r"^  meta_hard_s0 +waiting for inputs +hcrl train-meta ", res.stdout, re.M)
    assert lines[-1].startswith("39 runs: 7 to run, 32 waiting for inputs"), lines[-1]
    assert not (tmp_path / "run").exists()   # a dry run writes nothing
    for argv, message in ((["--scale", "huge"], "no scale 'huge' (scales: paper, smoke, toy)"),
                          (["--only", "subtask_polcy"], "no phase 'subtask_polcy'"),
                          (["--only", "meta_hard"], "phase meta_hard_s0 needs RUN/subtask_controller_s0/"
                                                    "subtask_controller.pt, which phase subtask_controller makes"),
                          (["--seeds", "0"], "--seeds must be >= 1")):
        res = hcrl("reproduce", "--run-dir", tmp_path / "run", *argv, timeout=120)
        assert res.returncode == 2 and message in res.stderr, (argv, res.stderr)


@pytest.mark.parametrize("text, message", [
    ('[[phase]]\nname = "a"\ncommand = "train-subtask"\nargs = ["--out", "{out}", "--init", "{b}/x.pt"]\n'
     'outputs = ["latest.pt"]\n', "names 'b', which is no earlier phase"),
    ('[[phase]]\nname = "a"\ncommand = "train-subtask"\nargs = ["--out", "{out}"]\noutputs = ["latest.pt"]\n'
     '[[phase]]\nname = "b"\ncommand = "eval-subtask"\nargs = ["--checkpoint", "{a}/best.pt"]\noutputs = ["x"]\n',
     "'a' declares the outputs ['latest.pt']"),
    ('[[phase]]\nname = "a"\ncommand = "train-subtask"\nargs = ["--iterations", "3"]\noutputs = ["latest.pt"]\n',
     "hcrl train-subtask has no flag --iterations"),
    ('[[phase]]\nname = "a"\ncommand = "train-subtask"\nargs = []\noutputs = ["latest.pt"]\n'
     '[scale.s.a]\nnum-env = 3\n', "[scale.s.a]: no hcrl train-subtask takes --num-env"),
    ('[[phase]]\nname = "a"\ncommand = "train-subtask"\nargs = []\noutputs = ["latest.pt"]\n'
     '[scale.s.all]\nno-log = 3\n', "--no-log takes true or false (a switch)"),
    ('[[phase]]\nname = "a"\ncommand = "train-rocket"\noutputs = []\n', "unknown command hcrl train-rocket"),
])
def test_a_bad_pipeline_file_is_refused_with_its_place(tmp_path, text, message):
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(PipelineError) as error:
        load_pipeline(path)
    assert message in str(error.value) and str(path) in str(error.value)


def test_the_digest_follows_arguments_and_input_contents_not_places(tmp_path):
    """A run is done only while its arguments and its inputs' contents are those recorded at its end; the
    run directory's place is not part of it. A changed run starts afresh, its old files moved aside."""
    pipeline = load_pipeline()
    for root in (tmp_path / "a", tmp_path / "b"):   # two run directories, the same input files
        for key, name in (("subtask_policy_s0", "latest.pt"), ("termination_s2_s0", "best.pt")):
            (root / key).mkdir(parents=True)
            (root / key / name).write_bytes(b"weights of " + key.encode())
    plan_a, plan_b = Plan(pipeline, "toy", 1, tmp_path / "a"), Plan(pipeline, "toy", 1, tmp_path / "b")
    combine = _phase_run(plan_a, "combined_s2_s0")
    first = plan_a.assess(combine)
    assert first.state == FRESH and first.task.digest == plan_b.assess(combine).task.digest
    assert first.task.recorded_argv[:2] == ["--actions", "RUN/subtask_policy_s0/latest.pt"]
    # An input's content, then an argument (another scale's --eval-episodes), change the digest.
    (tmp_path / "a" / "termination_s2_s0" / "best.pt").write_bytes(b"other weights")
    assert plan_a.assess(combine).task.digest != first.task.digest
    (tmp_path / "a" / "termination_s2_s0" / "best.pt").write_bytes(b"weights of termination_s2_s0")
    assert plan_a.assess(combine).task.digest == first.task.digest
    smoke = Plan(pipeline, "smoke", 1, tmp_path / "a").assess(combine)
    assert "--eval-episodes 40" in " ".join(smoke.task.argv) and smoke.task.digest != first.task.digest
    assert first.task.digest == digest_of("combine-subtask", first.task.recorded_argv, first.task.inputs)
    # Done when recorded so with its outputs; resumed when cut off; restarted when the digest moved.
    out = tmp_path / "a" / "combined_s2_s0"
    out.mkdir()
    (out / "phase.json").write_text(json.dumps({"digest": first.task.digest, "status": "running"}))
    assert plan_a.assess(combine).state == RESUME
    (out / "combined.pt").write_bytes(b"combined")
    (out / "phase.json").write_text(json.dumps({"digest": first.task.digest, "status": "done"}))
    assert plan_a.assess(combine).state == DONE
    (tmp_path / "a" / "subtask_policy_s0" / "latest.pt").write_bytes(b"a new policy")
    changed = plan_a.assess(combine)
    assert changed.state == RESTART
    moved = Path(plan_a.prepare(changed))
    assert moved.parent == tmp_path / "a" / SUPERSEDED and (moved / "combined.pt").exists() and not out.exists()
    assert plan_a.assess(_phase_run(plan_a, "termination_single_s0")).state == WAITING


def test_the_report_gives_each_cell_over_seeds_with_the_best_half(tmp_path):
    """Over three seeds a cell is mean ± std with the mean of the best (3 + 1) // 2 = 2 beside it, the
    paper's figure beside that; Table 2's rows read the declared paper row (from the evaluations' --json)."""
    from hcrl_ros.pipeline.report import write_report
    plan = Plan(load_pipeline(), "toy", 3, tmp_path)
    for seed, (success, hard) in enumerate(((0.99, 0.90), (0.97, 0.80), (0.95, 0.85))):
        for key, name, data in (
                (f"table1_s{seed}", "table1.json", {"table1": [
                    {"agent": "w/ Analogy", "set": "unseen", "reward": 0.3, "success": success, "accuracy": 0.99,
                     "paper": {"reward": 0.55, "success_pct": 99.8, "accuracy_pct": 99.6}}]}),
                (f"table4_s{seed}", "table4.json", {"table4": [
                    {"agent": "w/ Analogy", "column": "unseen", "reward": 0.5, "success": success, "accuracy": 0.9,
                     "paper": {"reward": 0.55, "success_pct": 99.8, "accuracy_pct": 99.6}}]}),
                (f"table2_hard_s{seed}", "eval.json", {"results": [
                    {"agent": "hierarchical", "world": "original", "split": "test1", "reward": -13.0,
                     "success": hard, "paper_row": "Hierarchical-TA-Analogy"}]})):
            (tmp_path / key).mkdir()
            (tmp_path / key / name).write_text(json.dumps(data))
            (tmp_path / key / "phase.json").write_text(json.dumps({"status": "done", "wall_s": 1.0, "attempts": [{}]}))
    text = write_report(plan).read_text()
    cell = json.loads((tmp_path / "report.json").read_text())["table1"]["w/ Analogy / unseen"]["success"]
    assert cell["values"] == [0.99, 0.97, 0.95] and cell["best_half"] == pytest.approx(0.98)
    assert cell["mean"] == pytest.approx(0.97) and cell["std"] == pytest.approx(0.02)
    assert "| unseen, w/ Analogy | 0.30 ± 0.00 (best half 0.30) | 97.0 ± 2.0% (best half 98.0%) |" in text
    assert "## Table 4" in text and "| unseen, w/ Analogy | 0.50 ± 0.00 (best half 0.50) | 97.0 ± 2.0% (best half " \
           "98.0%) | 90.0 ± 0.0% (best half 90.0%) | 0.55 / 99.8% / 99.6% |" in text
    assert "| Hierarchical-TA-Analogy (hard) | — | −13.00 ± 0.00 (best half −13.00) (85.0 ± 5.0% (best half " \
           "87.5%)) [−11.30 (81.3%)] |" in text


# ---------------------------------------------------------------------------------------------- real runs
def test_a_failed_phase_stops_what_needs_it_and_says_why(tmp_path):
    """A phase whose command fails is recorded failed, its log's last lines are printed, what reads its
    files is not run, the exit status is 1 and the report is written all the same."""
    pipeline = tmp_path / "p.toml"
    pipeline.write_text(
        '[[phase]]\nname = "broken"\ncommand = "eval"\nargs = ["--agent", "hierarchical", "--json"]\n'
        'stdout = "eval.json"\noutputs = ["eval.json"]\n'
        '[[phase]]\nname = "after"\ncommand = "eval"\nargs = ["--agent", "flat", "--checkpoint", "{broken}/eval.json"]\n'
        'outputs = ["x"]\n[scale.paper]\n')
    res = hcrl("reproduce", "--pipeline", pipeline, "--run-dir", tmp_path / "run", timeout=300)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "broken_s0: failed in" in res.stdout and "| hcrl eval: agent 'hierarchical' needs --checkpoint" in res.stdout
    assert "after_s0: not run: an input's phase failed" in res.stdout
    record = json.loads((tmp_path / "run" / "broken_s0" / "phase.json").read_text())
    assert record["status"] == "failed" and record["attempts"][0]["returncode"] == 2
    assert "| broken_s0 | failed |" in (tmp_path / "run" / "report.md").read_text()
    # run again: the failed run is tried again (same digest: in its directory), nothing else changes
    again = hcrl("reproduce", "--pipeline", pipeline, "--run-dir", tmp_path / "run", timeout=300)
    assert again.returncode == 1 and "broken_s0: start (resumes from its files)" in again.stdout
    assert len(json.loads((tmp_path / "run" / "broken_s0" / "phase.json").read_text())["attempts"]) == 2


def _wait_for(path: Path, proc, timeout: float):
    deadline = time.monotonic() + timeout
    while not path.exists():
        if not proc.running():
            raise AssertionError(f"exited {proc.returncode} before {path} appeared:\n{proc.output()[-3000:]}")
        if time.monotonic() > deadline:
            raise AssertionError(f"no {path} in {timeout} s:\n{proc.output()[-3000:]}")
        time.sleep(0.1)


def test_a_cut_off_run_continues_and_then_nothing_runs(tmp_path, process):
    """The toy scale's no_analogy phase (40 distillation iterations, latest.pt every 2): its runner and
    trainer are killed with SIGKILL once the first latest.pt is written; the same command then continues
    the trainer from that latest.pt (not from iteration 0), records both attempts and the run's figures;
    and a third time nothing runs."""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    run_dir = tmp_path / "run"
    argv = ["reproduce", "--scale", "toy", "--run-dir", run_dir, "--only", "no_analogy"]
    first = process([sys.executable, "-m", "hcrl_ros.cli", *argv], name="reproduce-cut")
    phase = run_dir / "no_analogy_s0"
    _wait_for(phase / "latest.pt", first, timeout=240)
    os.killpg(first.pgid, signal.SIGKILL)   # the runner and its trainer: one process group
    first.wait(30)
    assert json.loads((phase / "phase.json").read_text())["status"] == "running"
    cut_at = load_checkpoint(phase / "latest.pt", None).extra["iteration"]
    assert 0 < cut_at < 40

    again = hcrl(*argv, timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "(resumes from its files)" in again.stdout
    log = (phase / "log.txt").read_text()
    resumed = int(re.search(r"resumed \S+latest.pt at iteration (\d+)", log).group(1))
    assert cut_at <= resumed < 40 and log.count("--- attempt") == 2
    record = json.loads((phase / "phase.json").read_text())
    assert [a["status"] for a in record["attempts"]] == ["cut off", "done"]
    assert record["status"] == "done" and record["attempts"][1]["cpu_s"] > 0
    assert record["env_steps"] == 40 * 8 == load_checkpoint(phase / "latest.pt", None).extra["env_steps"]
    assert record["samples_per_s"] > 0 and record["timing"]["iterations"] == 40 - resumed
    report = json.loads((run_dir / "report.json").read_text())
    row = next(r for r in report["runs"] if r["key"] == "no_analogy_s0")
    assert row["status"] == "done" and row["attempts"] == 2 and row["wall_s"] > 0
    assert "| no_analogy_s0 | done |" in (run_dir / "report.md").read_text()

    start = time.monotonic()
    third = hcrl(*argv, timeout=300)
    assert third.returncode == 0, third.stdout + third.stderr
    assert "no_analogy_s0: done already" in third.stdout and "start" not in third.stdout
    assert len(json.loads((phase / "phase.json").read_text())["attempts"]) == 2
    print(f"a run with nothing to do took {time.monotonic() - start:.1f} s")


@pytest.mark.slow  # a local Ray instance takes 30-110 s to start and run two toy phases on these 2-core machines
def test_independent_phases_run_at_once_on_two_ray_workers(tmp_path):
    """With --workers 2, the two toy trainers that need nothing run at the same time as Ray tasks, and the
    combine that reads both starts after both ended. (Skipped where Ray is not installed: pip install
    '.[ray]'.)"""
    pytest.importorskip("ray")
    run_dir = tmp_path / "run"
    res = hcrl("reproduce", "--scale", "toy", "--run-dir", run_dir, "--only",
               "subtask_policy,termination_s2,combined_s2", "--workers", "2", timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "running on a local Ray instance, 2 workers" in res.stdout

    def span(key):
        attempt = json.loads((run_dir / key / "phase.json").read_text())["attempts"][-1]
        assert attempt["status"] == "done"
        return attempt["started"], attempt["finished"]
    (a0, a1), (b0, b1), (c0, _) = span("subtask_policy_s0"), span("termination_s2_s0"), span("combined_s2_s0")
    assert a0 < b1 and b0 < a1, "the two trainers did not overlap"
    assert c0 >= max(a1, b1)
    assert (run_dir / "combined_s2_s0" / "combined.pt").exists()


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_the_smoke_scale_runs_every_phase_and_ships(tmp_path):
    """`-m slow`: every phase at the smoke scale from an empty directory, the report's tables filled, the
    first seed's models shipped into a temporary models/ (loadable, the meta controllers recording the shipped
    subtask controller), and a second run that does nothing."""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.agents.flat_controller import FlatController
    from hcrl_ros.agents.meta_controller import MetaController
    from hcrl_ros.agents.subtask_controller import SubtaskController
    run_dir, models = tmp_path / "run", tmp_path / "models"
    start = time.monotonic()
    res = hcrl("reproduce", "--scale", "smoke", "--run-dir", run_dir, "--ship", "--models", models, timeout=3500)
    took = time.monotonic() - start
    assert res.returncode == 0, res.stdout[-5000:] + res.stderr[-3000:]
    print(f"smoke scale, whole pipeline: {took:.0f} s")
    report = json.loads((run_dir / "report.json").read_text())
    assert report["totals"]["done"] == report["totals"]["runs"] == 39
    assert {row["set"] for row in report["table1"].values()} == {"seen", "unseen"}
    assert {row["set"] for row in report["table4"].values()} == {"train", "unseen"}
    assert set(report["table2"]) == {"original", "forgiving"}
    assert len(report["table2"]["original"]) == 10 and len(report["table2"]["forgiving"]) == 4 and report["figure4"] and report["episode"]["gif"]
    assert (run_dir / "curves.png").exists() and (run_dir / report["figure4"]["png"]).exists()
    text = (run_dir / "report.md").read_text()
    for heading in ("## Table 1", "## Table 4", "## Table 2 (meta controller), original world", "forgiving world", "## Figure 4",
                    "## Learning curves", "## Shipped"):
        assert heading in text, heading
    for name in ("subtask_controller", "subtask_controller_no_analogy"):
        SubtaskController.load(models / f"{name}.pt")
    for name in ("meta_controller", "meta_controller_ac", "meta_controller_400", "meta_controller_soft",
                 "meta_controller_no_ta"):
        MetaController.load(models / f"{name}.pt")
        assert load_checkpoint(models / f"{name}.pt", None).extra["subtask_checkpoint"] == \
            str(models / "subtask_controller.pt")
    assert load_checkpoint(models / "meta_controller_plain.pt", None).extra["subtask_checkpoint"] == \
        str(models / "subtask_controller_no_analogy.pt")
    FlatController.load(models / "flat_controller.pt")
    again = hcrl("reproduce", "--scale", "smoke", "--run-dir", run_dir, timeout=600)
    assert again.returncode == 0 and " start" not in again.stdout and "(runs: 39 skipped)" in again.stdout
