"""Shorthand notation (SPEC 1) against transfer functions built by hand with control.tf."""

import control
import numpy as np
import pytest

from jaxfid.model.notation import NotationError, format_tf, parse, parse_factors, parse_rational

Z = 0.707

#: SPEC 1 / Tables 1-2 examples and the transfer function each one means, written out
#: by hand from the definition K (s+a) / ((s+b)(s^2 + 2 z w s + w^2)).
SPEC_EXAMPLES = {
    "22.95(0.4)/(0)": control.tf([22.95, 22.95 * 0.4], [1, 0]),
    "100/[0.707,10]": control.tf([100], [1, 2 * Z * 10, 100]),
    "10/(0)(10)": control.tf([10], [1, 10, 0]),
    "0.8(0)^2/[0.707,0.3]": control.tf([0.8, 0, 0], [1, 2 * Z * 0.3, 0.09]),
    "0.238(0.2)/(10)": control.tf([0.238, 0.238 * 0.2], [1, 10]),
    "625/[0.707,25]": control.tf([625], [1, 2 * Z * 25, 625]),
    "0.25(0)/(0.81)": control.tf([0.25, 0], [1, 0.81]),
}

RATIONAL_EXAMPLES = {
    "1/s^2": control.tf([1], [1, 0, 0]),
    "2*(s+1)/(s^2+3)": control.tf([2, 2], [1, 0, 3]),
    "2*(s+1)/(s**2+3)": control.tf([2, 2], [1, 0, 3]),
    "10/(s*(s+10))": control.tf([10], [1, 10, 0]),
}

S_POINTS = np.array([0.1j, 1j, 2j, 10j, 0.5 + 3j, -2.0 + 0.7j])


def _values(tf, s=S_POINTS):
    return np.array([complex(tf(x)) for x in s])


def _coeffs(tf):
    """(num, den) normalised to a monic denominator, leading zeros trimmed."""
    num = np.trim_zeros(np.atleast_1d(np.asarray(tf.num[0][0], float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(tf.den[0][0], float)), "f")
    return num / den[0], den / den[0]


@pytest.mark.parametrize("text", list(SPEC_EXAMPLES))
def test_spec_examples_match_hand_built(text):
    """parse(text) equals the hand-built control.tf of SPEC 1 (coefficients and values)."""
    got, ref = parse(text), SPEC_EXAMPLES[text]
    for a, b in zip(_coeffs(got), _coeffs(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(_values(got), _values(ref), rtol=1e-12)


def test_spec_printed_coefficients():
    """SPEC 1 prints the expanded denominators: s^2+14.14 s+100 and s^2+0.4242 s+0.09."""
    np.testing.assert_allclose(_coeffs(parse("100/[0.707,10]"))[1], [1, 14.14, 100], rtol=1e-12)
    np.testing.assert_allclose(_coeffs(parse("0.8(0)^2/[0.707,0.3]"))[1], [1, 0.4242, 0.09], rtol=1e-12)


@pytest.mark.parametrize("text", list(SPEC_EXAMPLES))
def test_round_trip_parse_format_parse(text):
    """parse -> format_tf -> parse gives the same transfer function; reference: the hand-built tf.

    The canonical strings of SPEC 1 are also reproduced character for character.
    """
    s = format_tf(parse(text))
    assert s == text
    np.testing.assert_allclose(_values(parse(s)), _values(SPEC_EXAMPLES[text]), rtol=1e-9)


@pytest.mark.parametrize("text", list(RATIONAL_EXAMPLES))
def test_rational_expressions(text):
    """parse / parse_rational of an expression in s equal the hand-built control.tf."""
    ref = RATIONAL_EXAMPLES[text]
    for got in (parse(text), parse_rational(text)):
        for a, b in zip(_coeffs(got), _coeffs(ref)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("text", list(RATIONAL_EXAMPLES))
def test_rational_round_trip(text):
    """Rational expression -> shorthand -> parse: same values as the hand-built tf (to 1e-5:
    format_tf writes 6 significant digits, e.g. [0,1.73205] for s^2+3)."""
    again = parse(format_tf(parse(text)))
    np.testing.assert_allclose(_values(again), _values(RATIONAL_EXAMPLES[text]), rtol=1e-5)


def test_repeated_and_mixed_factors():
    """K(a)^2[z,w]/(b)^3 against polynomial products written with numpy.polymul."""
    got = parse("3(1)^2[0.5,2]/(4)^3")
    num = 3 * np.polymul(np.polymul([1, 1], [1, 1]), [1, 2.0, 4.0])
    den = np.polymul(np.polymul([1, 4], [1, 4]), [1, 4])
    np.testing.assert_allclose(_values(got), _values(control.tf(num, den)), rtol=1e-12)
    k, n, d = parse_factors("3(1)^2[0.5,2]/(4)^3")
    assert k == 3.0
    np.testing.assert_allclose(n, num / 3)
    np.testing.assert_allclose(d, den)


def test_pure_gains():
    """'0.829' is the constant 0.829, '1' is 1 and '0' is 0 (Table 2 and Table 1's perfect/static)."""
    assert complex(parse("0.829")(1j)) == pytest.approx(0.829)
    assert complex(parse("1")(3j)) == pytest.approx(1.0)
    assert complex(parse("0")(3j)) == 0
    assert format_tf(parse("0")) == "0"


@pytest.mark.parametrize(
    "text",
    ["22.95(0.4/(0)", "abc", "1/[0.7]", "[0.7,1", "2(1)x", "1//2", "1/(1)/(2)", "(0)^0",
     "1/[0.5,0]", "1/0"],
)
def test_malformed_shorthand_raises_naming_string(text):
    """Malformed shorthand raises NotationError whose message quotes the string."""
    with pytest.raises(NotationError) as exc:
        parse(text)
    assert repr(text) in str(exc.value)


@pytest.mark.parametrize("bad", ["", "   ", None, 5])
def test_empty_or_non_string_raises(bad):
    """An empty or non-string shorthand raises NotationError naming what was given."""
    with pytest.raises(NotationError) as exc:
        parse_factors(bad)
    assert repr(bad) in str(exc.value)


@pytest.mark.parametrize(
    "text",
    ["__import__('os')", "s.real", "s**0.5", "s^-1", "1/(s", "open('x')", "[s]", "s if 1 else 2"],
)
def test_rational_rejects_non_arithmetic(text):
    """parse_rational refuses anything but numbers, s, + - * / and integer powers
    (never evaluates code), with a NotationError quoting the string."""
    with pytest.raises(NotationError) as exc:
        parse_rational(text)
    assert repr(text) in str(exc.value)


def test_notation_error_is_value_error():
    """NotationError is a ValueError, so callers catching ValueError (the CLI) see it."""
    assert issubclass(NotationError, ValueError)


@pytest.mark.parametrize("text", ["1/0", "s/0"])
def test_rational_division_by_zero_is_notation_error(text):
    """A zero denominator in a rational expression is a NotationError naming the string."""
    with pytest.raises(NotationError) as exc:
        parse_rational(text)
    assert repr(text) in str(exc.value)
