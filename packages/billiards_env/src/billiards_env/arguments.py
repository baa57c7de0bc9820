"""Argument types for command lines built on this package: numbers are refused
when the command is parsed, with argparse's one-line message."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """An int >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def nonnegative_int(text: str) -> int:
    """An int >= 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def fps(text: str) -> float:
    """Frames per second in (0, 100]: GIF frame durations are whole hundredths of a second."""
    value = float(text)
    if not 0 < value <= 100:
        raise argparse.ArgumentTypeError(f"must be in (0, 100], got {text}")
    return value


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help line ends in its default: ``(default: X)`` is appended to an option
    that takes a value and has a default, unless its help already says ``(default``. Flags (off
    unless given), required options and options whose default is None (their help says what
    happens) get nothing appended. Lists print as the command line writes them."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("(default" in text or action.nargs == 0 or action.required or default is None
                or default is argparse.SUPPRESS or not action.option_strings):
            return text
        if isinstance(default, list | tuple):
            return text + " (default: " + " ".join(str(d) for d in default).replace("%", "%%") + ")"
        return text + " (default: %(default)s)"


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser with :class:`HelpFormatter`, for the commands and their subcommands
    (``add_subparsers`` makes parsers of the same class)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def help_problems(parser: argparse.ArgumentParser, path: str = "") -> list[str]:
    """The options and commands of ``parser`` and all its subcommands that have no help line, or
    (taking a value, optional, not required) whose help shows no default; [] when none."""
    problems = []
    prog = path or parser.prog
    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helped = {a.dest for a in action._choices_actions if a.help}
            for name, sub in action.choices.items():
                if name not in helped:
                    problems.append(f"{prog} {name}: command without help")
                problems += help_problems(sub, f"{prog} {name}")
            continue
        name = "/".join(action.option_strings) or action.dest
        if not action.help or action.help is argparse.SUPPRESS:
            problems.append(f"{prog} {name}: no help")
        elif action.option_strings and action.nargs != 0 and not action.required:
            if "default" not in formatter._expand_help(action):
                problems.append(f"{prog} {name}: help shows no default")
    return problems
