"""The `hcrl` command line: every command's --help works, every `hcrl ...` command of README.md, docs/ros.md,
docs/training.md, docs/reproduction.md and models/README.md parses (flags spelt in full), the trainers' flags
are generated from their options dataclasses (same defaults, nothing unread), and building a parser imports
nothing heavy."""
import argparse
import contextlib
import dataclasses
import io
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


# The pages whose commands are checked: every `hcrl ...` line of their code blocks and every inline `hcrl ...`
# span of three words or more. docs/design.md and docs/experiments.md are left out: they record commands as they
# were run, flags since removed included.
PAGES = ("README.md", "docs/ros.md", "docs/training.md", "docs/reproduction.md", "models/README.md")
CODE_BLOCK = re.compile(r"```[a-z]*\n(.*?)```", flags=re.S)


def commands_in(text: str, inline: bool | None = None) -> list[list[str]]:
    """Each `hcrl ...` command of a Markdown page, as argv without the leading `hcrl`: the lines of its code
    blocks (a line ending in a backslash continues on the next), then its inline code spans (only the one or
    the other with `inline` False or True)."""
    lines = [] if inline else \
        [line for block in CODE_BLOCK.findall(text) for line in block.replace("\\\n", " ").splitlines()]
    lines += [] if inline is False else \
        [span for span in re.findall(r"`(hcrl\s[^`]+)`", CODE_BLOCK.sub("", text))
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


def page_commands() -> list[tuple[str, bool, list[str]]]:
    """(page, inline, argv) of every command the pages show."""
    return [(page, inline, argv) for page in PAGES for inline in (False, True)
            for argv in commands_in((ROOT / page).read_text(), inline)]


def readme_commands() -> list[list[str]]:
    return [argv for page, _, argv in page_commands() if page == "README.md"]


def _option_strings(parser: argparse.ArgumentParser) -> set[str]:
    """Every option string of a parser and of its subcommands' parsers, at any depth."""
    found = set()
    for action in parser._actions:
        found.update(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                found |= _option_strings(child)
    return found


# What an inline span may leave out: it names a command and a flag in prose (`hcrl render --bag`).
INCOMPLETE = re.compile(r"expected one argument|the following arguments are required")


def command_problems(argv: list[str], inline: bool = False) -> list[str]:
    """What is wrong with `hcrl ARGV` as a page shows it (nothing is run): an unknown command, a flag the
    command does not have (spelt in full: argparse would take an abbreviation), an argument its parser
    refuses or leaves over (a value or argument left out, in an inline span)."""
    name = argv[0]
    if name not in COMMANDS:
        return [f"unknown command hcrl {name}"]
    parser = build_parser(only=name)
    known = _option_strings(parser)
    problems = [f"unknown flag {word.split('=')[0]}" for word in argv[1:]
                if word.startswith("--") and word.split("=")[0] not in known]
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            _, unknown = parser.parse_known_args(argv)
    except SystemExit:
        error = stderr.getvalue().strip().splitlines()[-1]
        return problems + ([] if inline and INCOMPLETE.search(error) else [f"refused: {error}"])
    return problems + [f"not accepted: {word}" for word in unknown]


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
    assert {"run", "eval", "train-subtask", "train-meta", "train-offline", "reproduce"} <= names, names


@pytest.mark.parametrize("page", PAGES)
def test_every_page_shows_commands(page):
    assert len(commands_in((ROOT / page).read_text())) >= 3, f"{page}: no hcrl commands found (moved? renamed?)"


def test_the_pages_together_show_every_trainer():
    names = {argv[0] for _, _, argv in page_commands()}
    assert {"run", "eval", "train-subtask", "train-meta", "train-flat", "train-offline", "reproduce", "ship",
            "table1", "table2", "table3", "table4"} <= names, names


@pytest.mark.parametrize("page,inline,argv", page_commands(),
                         ids=lambda x: x if isinstance(x, str) else "" if isinstance(x, bool) else " ".join(x)[:80])
def test_page_command_parses(page, inline, argv, capsys):
    """The page's command is known, its --help works, and every flag it uses is one the command has."""
    assert command_problems(argv, inline) == [], f"{page}: hcrl {' '.join(argv)}"
    with pytest.raises(SystemExit) as exit_:
        main([argv[0], "--help"])
    assert exit_.value.code == 0


def test_a_wrong_command_in_a_page_is_caught():
    """The check can fail: a misspelt, abbreviated or unknown flag, a bad value, a stray argument, an unknown
    command, in a code block (continued lines too) or inline."""
    page = ("Run `hcrl eval --agent flat\n--no-such-flag 3` first.\n\n"
            "```bash\nhcrl run --episodes 3 \\\n    --splitt test1   # a comment\nhcrl run --epis 3\n"
            "hcrl run --episodes three\nhcrl bag info out/bag --fast\nhcrl trian-meta --out x\n"
            "hcrl send \"Visit cow; Pick up all milk\" --timeout 60; hcrl bag info out/bag\n```\n")
    commands = commands_in(page)
    assert commands == [["run", "--episodes", "3", "--splitt", "test1"], ["run", "--epis", "3"],
                        ["run", "--episodes", "three"], ["bag", "info", "out/bag", "--fast"],
                        ["trian-meta", "--out", "x"], ["send", "Visit cow; Pick up all milk", "--timeout", "60"],
                        ["bag", "info", "out/bag"], ["eval", "--agent", "flat", "--no-such-flag", "3"]]
    problems = [command_problems(argv) for argv in commands]
    assert [bool(p) for p in problems] == [True, True, True, True, True, False, False, True], problems
    assert problems[0][0] == "unknown flag --splitt" and problems[1][0] == "unknown flag --epis"
    assert problems[2][0].startswith("refused:") and problems[4] == ["unknown command hcrl trian-meta"]
    # inline, a flag without its value names the flag; a wrong flag is still wrong
    assert command_problems(["render", "--bag"], inline=True) == []
    assert command_problems(["render", "--bag"]) != [] and command_problems(["render", "--bagg"], inline=True) != []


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
