"""Blended prompts: parsing, normalisation, padding, and the errors a bad blend gives."""

import pytest

from posealign_jax.pipeline import Blend, BlendError, blend_table, is_blend, parse_prompt


@pytest.mark.parametrize("prompt, expected", [
    ("a giraffe", Blend((1.0,), ("a giraffe",))),
    ("2 giraffes", Blend((1.0,), ("2 giraffes",))),
    ("a giraffe+a pig", Blend((1.0,), ("a giraffe+a pig",))),
    ("0.7 a giraffe + 0.3 a pig", Blend((0.7, 0.3), ("a giraffe", "a pig"))),
    ("3 a giraffe + 1 a pig", Blend((0.75, 0.25), ("a giraffe", "a pig"))),
    ("0 a giraffe + 1 a pig", Blend((0.0, 1.0), ("a giraffe", "a pig"))),
    ("1e-1 a horse  +  .1 a pig + 0.2 an elephant", Blend((0.25, 0.25, 0.5), ("a horse", "a pig", "an elephant"))),
])
def test_prompts_parse_to_normalised_blends(prompt, expected):
    got = parse_prompt(prompt)
    assert got.texts == expected.texts
    assert got.weights == pytest.approx(expected.weights)
    assert is_blend(prompt) == (len(expected.texts) > 1)


@pytest.mark.parametrize("prompt, message", [
    ("-0.3 a giraffe + 1.3 a pig", "negative"),
    ("nan a giraffe + 0.5 a pig", "not a finite number"),
    ("0.5 a giraffe + inf a pig", "not a finite number"),
    ("0 a giraffe + 0 a pig", "sum to 0"),
    ("0.5 + 0.5 a pig", "no text"),
    ("0.5 a giraffe + a pig", "has no weight"),
])
def test_bad_blends_are_named(prompt, message):
    with pytest.raises(BlendError, match=message):
        parse_prompt(prompt)


def test_blend_table_pads_every_prompt_to_the_longest_blend_with_weight_zero():
    texts, weights = blend_table(["a pig", "0.25 a giraffe + 0.75 a pig", "0.2 a horse + 0.3 a pig + 0.5 a giraffe"])
    assert texts == (("a pig",) * 3, ("a giraffe", "a pig", "a giraffe"), ("a horse", "a pig", "a giraffe"))
    assert weights[0] == (1.0, 0.0, 0.0) and weights[1] == pytest.approx((0.25, 0.75, 0.0))
