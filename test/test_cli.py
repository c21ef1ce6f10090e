"""The `hcrl` command line: every command's --help works, every `hcrl ...` line of README.md parses, the
trainers' flags are generated from their options dataclasses (same defaults, nothing unread), and building
a parser imports nothing heavy."""
import argparse
import dataclasses
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from hcrl_ros.cli import ARGUMENTS, build_parser, command_flags, command_parser, main
from hcrl_ros.command_table import COMMANDS
from hcrl_ros.options import add_arguments, cli_fields, flag_of, from_args
from hcrl_ros.training import run_options

ROOT = Path(__file__).resolve().parents[1]
TRAINERS = {"train-subtask": run_options.SubtaskRunOptions, "train-teachers": run_options.TeacherRunOptions,
            "train-meta": run_options.MetaRunOptions, "train-flat": run_options.FlatRunOptions,
            "train-offline": run_options.OfflineOptions}


def readme_commands() -> list[list[str]]:
    """Each `hcrl ...` command in README.md's code blocks and in the model card's inline code (the commands
    that made each shipped file), as argv without the leading `hcrl`."""
    text = (ROOT / "README.md").read_text()
    lines = [line for block in re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S) for line in block.splitlines()]
    lines += [span for span in re.findall(r"`(hcrl [^`]+)`", (ROOT / "models" / "README.md").read_text())
              if len(span.split()) > 2]  # `hcrl ship` alone names a command; it is not a command line
    commands = []
    for line in lines:
        # commands separated by ';' outside quotes (`hcrl send "Visit cow; Pick up all milk"` is one)
        lexer = shlex.shlex(line, posix=True, punctuation_chars=";")
        lexer.whitespace_split = True
        parts = [[]]
        for word in lexer:
            if word == ";":
                parts.append([])
            else:
                parts[-1].append(word)
        commands += [words[1:] for words in parts if len(words) >= 2 and words[0] == "hcrl"]
    return commands


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_a_help(name, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([name, "--help"])
    assert exit_.value.code == 0
    assert "usage: hcrl " + name in capsys.readouterr().out


def test_each_command_of_the_table_has_its_arguments_in_its_order():
    assert list(ARGUMENTS) == list(COMMANDS)


@pytest.mark.parametrize("name", ["eval", "train-meta", "reproduce"])
def test_a_command_s_own_parser_is_the_one_hcrl_runs(name, capsys):
    """What the pipeline checks a phase's flags against (command_flags) is what `hcrl NAME` accepts."""
    with pytest.raises(SystemExit):
        main([name, "--help"])
    assert command_parser(name).format_help() == capsys.readouterr().out
    flags = command_flags(name)
    assert flags["--help"] is False and all(flag.startswith("-") for flag in flags)
    if name == "train-meta":
        assert flags["--seed"] is True


@pytest.mark.parametrize("argv", [[], ["bag", "repair"]], ids=["hcrl", "hcrl bag repair"])
def test_help_descriptions_are_whole_sentences(argv, capsys):
    """The description under the usage line (taken from a docstring) is not cut at the docstring's line end."""
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    description = " ".join(capsys.readouterr().out.split("\n\n")[1].split())
    assert description.endswith("."), description


def test_readme_has_hcrl_commands():
    names = {argv[0] for argv in readme_commands()}
    assert {"run", "eval", "train-subtask", "train-meta", "train-flat", "train-offline"} <= names, names


@pytest.mark.parametrize("argv", readme_commands(), ids=lambda argv: " ".join(argv)[:80])
def test_readme_command_parses(argv, capsys):
    """The README's command is known, its --help works, and every flag it uses is accepted."""
    name = argv[0]
    assert name in COMMANDS, f"README: unknown command hcrl {name}"
    with pytest.raises(SystemExit) as exit_:
        main([name, "--help"])
    assert exit_.value.code == 0
    _, unknown = build_parser(only=name).parse_known_args(argv)
    assert unknown == [], f"hcrl {' '.join(argv)}: not accepted: {unknown}"


@pytest.mark.parametrize("command", sorted(TRAINERS))
def test_trainer_flags_default_to_the_dataclass(command):
    """A trainer's command line without flags gives its options dataclass's defaults, field for field."""
    cls = TRAINERS[command]
    argv = [command] + (["--bags", "b"] if command == "train-offline" else [])
    args = build_parser(only=command).parse_args(argv)
    assert from_args(cls, args) == cls()


@pytest.mark.parametrize("cls", sorted(TRAINERS.values(), key=lambda c: c.__name__), ids=lambda c: c.__name__)
def test_every_option_is_read_by_the_code(cls):
    """Each field of a trainer's options (so each generated flag) is read somewhere in the package."""
    source = "\n".join(p.read_text() for p in (ROOT / "hcrl_ros").rglob("*.py"))
    for f in dataclasses.fields(cls):
        assert re.search(rf"\b(options|self)\.{f.name}\b", source), f"{cls.__name__}.{f.name} is read nowhere"


def test_generated_flags_follow_the_fields():
    cls = run_options.MetaRunOptions
    assert flag_of(cls, "out_dir") == "--out"            # named in the base class
    assert flag_of(cls, "update_scheme") == "--scheme"
    assert flag_of(cls, "analogy") == "--no-analogy"     # a bool defaulting to True
    assert flag_of(cls, "actor_critic_num_envs") == "--actor-critic-num-envs"
    parser = add_arguments(argparse.ArgumentParser(), cls)
    args = parser.parse_args(["--scheme", "soft", "--no-analogy", "--num-envs", "8", "--init", "x.pt"])
    options = from_args(cls, args)
    assert (options.update_scheme, options.analogy, options.num_envs, options.init_checkpoint) == \
        ("soft", False, 8, "x.pt")
    with pytest.raises(SystemExit):
        parser.parse_args(["--scheme", "medium"])           # choices where the code checks the value
    assert all(kind in (int, float, str, bool) for _, kind, _ in cli_fields(cls))


def test_removed_flags_are_gone():
    helps = {name: command_parser(name).format_help() for name in ("train-subtask", "train-meta")}
    for flag in ("--termination-list-objects-cap", "--curriculum-success", "--imitation-world"):
        assert not any(flag in text for text in helps.values()), flag


def _modules_after(argv) -> set[str]:
    code = ("import sys\nfrom hcrl_ros.cli import main\ntry:\n    main(%r)\nexcept SystemExit:\n    pass\n"
            "print(' '.join(m for m in ('torch', 'rclpy', 'numpy') if m in sys.modules), file=sys.stderr)" % argv)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    return set(res.stderr.strip().splitlines()[-1].split()) if res.stderr.strip() else set()


def test_building_the_parser_imports_nothing_heavy():
    assert not _modules_after(["--help"]) & {"torch", "rclpy"}
    assert "rclpy" not in _modules_after(["eval", "--help"])
    assert not _modules_after(["train-meta", "--help"]) & {"torch", "rclpy"}
