"""What the command lines share: one-line usage errors and exit codes, a parser that raises them, warnings as
one line, JSON output, and command lines generated from frozen config dataclasses (the experiments' scripts).

Public names:

- Errors and exit codes: ``UsageError``, ``USAGE_ERROR`` (2), ``INTERRUPTED`` (130), ``Parser`` (an
  ``argparse.ArgumentParser`` whose errors raise ``UsageError``), ``run_main`` (a CLI's ``main``: one ``PROG: error:``
  line and exit status 2 for bad input, 130 after Ctrl-C).
- Output: ``write_json``, ``jsonable`` (strict JSON, written atomically); ``print_warnings`` (chosen warnings as
  one ``PROG: warning:`` line).
- Generated command lines: ``config_parser``, ``parse_config`` (one ``--field`` per dataclass field).
- Shared flag values: ``concept_arg`` (``--concept NAME=FILE``), ``seed_arg`` and ``SEEDS`` (the seeds a PRNG key
  takes: 64-bit signed integers).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import types
import typing
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from ._io import jsonable, write_json

__all__ = ["INTERRUPTED", "SEEDS", "USAGE_ERROR", "Parser", "UsageError", "concept_arg", "config_parser", "jsonable", "parse_config",
           "print_warnings", "run_main", "seed_arg", "write_json"]

#: exit status of a CLI after bad input (one line on stderr), and after Ctrl-C (128 + SIGINT).
USAGE_ERROR, INTERRUPTED = 2, 130

#: the seeds ``jax.random.PRNGKey`` takes (it stores a seed as a signed 64-bit integer).
SEEDS = range(-(2**63), 2**63)


class UsageError(Exception):
    """A bad command line or input, reported as one line with exit status 2."""


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` raising :class:`UsageError` instead of printing its usage block and exiting."""

    def error(self, message: str):
        raise UsageError(message)


@contextlib.contextmanager
def print_warnings(prog: str, *categories: type[Warning]) -> Iterator[None]:
    """Inside the block, warnings of ``categories`` are printed at once as one ``PROG: warning: <first line>`` line
    on stderr (once per distinct line: a bundle loaded for two models warns once); other warnings are shown as usual."""
    with warnings.catch_warnings():
        shown = warnings.showwarning
        printed: set[str] = set()

        def show(message, category, filename, lineno, file=None, line=None):
            if issubclass(category, categories):
                text = f"{prog}: warning: {(str(message).splitlines() or [''])[0]}"
                if text not in printed:
                    printed.add(text)
                    print(text, file=sys.stderr)
            else:
                shown(message, category, filename, lineno, file, line)

        for c in categories:
            warnings.simplefilter("always", c)
        warnings.showwarning = show
        yield


def run_main(prog: str, body: Callable[[], int], *, errors: tuple[type[BaseException], ...] = (),
             interrupted: str | None = None) -> int:
    """A CLI's entry point: ``body()``'s exit status; a :class:`UsageError` (or one of ``errors``, the library's
    bad-input errors) is one ``PROG: error: ...`` line on stderr and ``USAGE_ERROR``; ``--help`` exits 0. With
    ``interrupted`` (the hint to print), Ctrl-C is one ``PROG: <hint>`` line and ``INTERRUPTED``."""
    try:
        return body()
    except (UsageError, *errors) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return USAGE_ERROR
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except KeyboardInterrupt:
        if interrupted is None:
            raise
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return INTERRUPTED


def concept_arg(text: str) -> tuple[str, str]:
    """``--concept NAME=FILE`` as (name, file) (``run`` and ``evaluate``); argparse's error for anything else."""
    name, eq, path = text.partition("=")
    if not eq or not name.strip() or not path.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: give NAME=FILE, e.g. elephant-ref=elephant.safetensors")
    return name.strip(), path.strip()


def seed_arg(text: str) -> int:
    """``--seed N``: an integer in :data:`SEEDS`; argparse's error for anything else."""
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if seed not in SEEDS:
        raise argparse.ArgumentTypeError(f"{text} is out of range: a seed is a 64-bit signed integer (|seed| < 2**63)")
    return seed


# --- command lines generated from a frozen config dataclass (experiments/*.py) -----------------------------------------


def _base_type(hint: Any) -> tuple[Any, bool]:
    """(the non-None type, whether None is allowed) of a field annotation."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0], len(args) < len(typing.get_args(hint))
    return hint, False


def _converter(hint: Any):
    base, optional = _base_type(hint)

    def convert(text: str):
        if optional and text.lower() == "none":
            return None
        if typing.get_origin(base) is tuple:
            inner = typing.get_args(base)[0]
            return tuple(inner(p) for p in text.split(",") if p.strip())
        if base is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")
            return text.lower() in ("true", "1")
        return base(text)

    return convert


def config_parser(cls: type, *, description: str = "") -> argparse.ArgumentParser:
    """An argparse parser with one ``--field`` per field of the frozen dataclass ``cls`` (defaults from it)."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=_converter(hints[f.name]),
                            default=default, help=f"(default: {shown})")
    return parser


def parse_config(cls: type, argv: Sequence[str] | None = None, *, description: str = "", extra=()):
    """``(config, namespace)``: the dataclass from the command line, and the parsed namespace (for ``extra`` flags).

    ``extra`` is a sequence of ``(flag, kwargs)`` added to the parser, e.g. ``("--resume", {"action": "store_true"})``.
    """
    parser = config_parser(cls, description=description)
    for flag, kwargs in extra:
        parser.add_argument(flag, **kwargs)
    ns = parser.parse_args(argv)
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in vars(ns).items() if k in names}), ns
