"""Every option of both command lines has a help line that shows its default (issue 13)."""

import argparse

import pytest

from billiards_env.arguments import HelpFormatter, help_problems
from billiards_env.cli import build_parser as env_parser
from gnn_agent.cli import build_parser as agent_parser


def _parsers(parser, path=""):
    yield path or parser.prog, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, f"{path or parser.prog} {name}")


@pytest.mark.parametrize("build", [env_parser, agent_parser], ids=["billiards-env", "gnn-agent"])
def test_every_option_and_command_has_help_with_its_default(build):
    parser = build()
    assert help_problems(parser) == []
    for name, sub in _parsers(parser):
        assert sub.formatter_class is HelpFormatter, name  # subcommands show defaults too
        sub.format_help()  # every help string formats (no stray %)


def test_help_problems_finds_what_is_missing():
    from billiards_env.arguments import ArgumentParser

    parser = ArgumentParser(prog="x")
    parser.add_argument("--plain", type=int, default=3)
    parser.add_argument("--helped", type=int, default=3, help="a number")
    parser.add_argument("--optional", help="a path")
    parser.add_argument("--flag", action="store_true")
    sub = parser.add_subparsers().add_parser("cmd")
    sub.add_argument("thing")
    assert help_problems(parser) == ["x --plain: no help", "x --optional: help shows no default", "x --flag: no help",
                                     "x cmd: command without help", "x cmd thing: no help"]
    assert "a number (default: 3)" in " ".join(parser.format_help().split())


def test_the_help_of_evaluate_shows_the_defaults_issue_13_names():
    text = " ".join(agent_parser()._subparsers._group_actions[0].choices["evaluate"].format_help().split())
    for option, default in (("--episodes EPISODES", "100"), ("--population POPULATION", "64"),
                            ("--seed SEED", "0"), ("--out OUT", "reports/evaluate")):
        after = text.split(option, 2)[-1]
        assert f"(default: {default})" in after.split(" --", 1)[0], option
