"""The command lines' shared helpers: ``print_warnings`` and ``seed_arg``."""

import argparse
import warnings

import pytest

from posealign_jax import cli


class _Chosen(UserWarning):
    pass


def test_print_warnings_prints_each_distinct_line_once_and_leaves_other_warnings_alone(capsys):
    with cli.print_warnings("tool", _Chosen):
        warnings.warn("the bundle is a trial one\nmore detail", _Chosen)
        warnings.warn("the bundle is a trial one\nmore detail", _Chosen)  # e.g. one bundle loaded for two models
        warnings.warn("another thing", _Chosen)
        with pytest.warns(RuntimeWarning):
            warnings.warn("not chosen", RuntimeWarning)
    assert capsys.readouterr().err.splitlines() == ["tool: warning: the bundle is a trial one", "tool: warning: another thing"]


@pytest.mark.parametrize("text, expected", [("0", 0), ("-7", -7), (str(2**63 - 1), 2**63 - 1), (str(-(2**63)), -(2**63))])
def test_seed_arg_takes_every_64_bit_signed_integer(text, expected):
    assert cli.seed_arg(text) == expected


@pytest.mark.parametrize("text, message", [(str(2**63), "out of range"), (str(-(2**63) - 1), "out of range"),
                                           ("1.5", "not an integer"), ("x", "not an integer")])
def test_seed_arg_refuses_what_a_prng_key_cannot_take(text, message):
    with pytest.raises(argparse.ArgumentTypeError, match=message):
        cli.seed_arg(text)
