"""Command-line options derived from config dataclasses, so that a default, a
type check and a help line are written once, on the dataclass field.

A field declared with :func:`option` becomes ``--field-name``; a bool that
defaults to True becomes ``--no-field-name``. Numbers are checked when the
command line is parsed (argparse's one-line error, exit status 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
from collections.abc import Callable, Iterable
from typing import Any

from billiards_env.arguments import nonnegative_int, positive_int

__all__ = ["add_options", "device", "from_args", "learning_rate", "nonnegative_float", "nonnegative_int", "option",
           "positive_float", "positive_int"]


def option(default: Any, help: str, type: Callable[[str], Any] | None = None) -> Any:
    """A dataclass field with its command-line help and parse type."""
    return dataclasses.field(default=default, metadata={"help": help, "type": type})


def add_options(parser: argparse.ArgumentParser, cls: type, names: Iterable[str] | None = None,
                help_suffix: str = "") -> None:
    """Add ``--name`` options for the :func:`option` fields of dataclass ``cls`` (all, or ``names``)."""
    fields = {f.name: f for f in dataclasses.fields(cls) if "help" in f.metadata}
    for name in names if names is not None else fields:
        f = fields[name]
        flag = "--" + name.replace("_", "-")
        text = f.metadata["help"] + help_suffix
        if isinstance(f.default, bool):
            if f.default:
                parser.add_argument(f"--no-{name.replace('_', '-')}", dest=name, action="store_false",
                                    help=f"turn off: {text}")
            else:
                parser.add_argument(flag, dest=name, action="store_true", help=text)
            continue
        kind = f.metadata["type"] or type(f.default)
        default = "none" if f.default is None else f.default
        parser.add_argument(flag, dest=name, type=kind, default=f.default, help=f"{text} (default: {default})")


def from_args(cls: type, args: argparse.Namespace, **overrides: Any) -> Any:
    """An instance of ``cls`` from the options :func:`add_options` added (the others keep their defaults)."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    return cls(**{**values, **overrides})


def _number(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def _finite_from(low: float, strict: bool, doc: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        value = _number(text)
        if value < low or (strict and value == low):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {low:g}, got {value}")
        return value

    parse.__doc__ = doc
    return parse


positive_float = _finite_from(0.0, True, "A finite number > 0.")
nonnegative_float = _finite_from(0.0, False, "A finite number >= 0.")


def unit_float(text: str) -> float:
    """A number in [0, 1]."""
    value = nonnegative_float(text)
    if value > 1:
        raise argparse.ArgumentTypeError(f"must be <= 1, got {value}")
    return value


def open_unit_float(text: str) -> float:
    """A number strictly between 0 and 1."""
    value = unit_float(text)
    if value in (0.0, 1.0):
        raise argparse.ArgumentTypeError(f"must be strictly between 0 and 1, got {value}")
    return value


#: a learning rate above this diverges at once with Adam
MAX_LEARNING_RATE = 1.0


def learning_rate(text: str) -> float:
    """A number in (0, MAX_LEARNING_RATE]."""
    value = positive_float(text)
    if value > MAX_LEARNING_RATE:
        raise argparse.ArgumentTypeError(f"must be <= {MAX_LEARNING_RATE}, got {value}")
    return value


DEVICE_PATTERN = re.compile(r"cpu|cuda(:\d+)?|mps")


def device(text: str) -> str:
    """A torch device name: cpu, cuda, cuda:N or mps."""
    if not DEVICE_PATTERN.fullmatch(text):
        raise argparse.ArgumentTypeError(f"must be cpu, cuda, cuda:N or mps, got {text!r}")
    return text
