"""McRuer shorthand transfer-function notation (SPEC section 1).

The paper's tables write transfer functions as ``K(a)/(b)[z,w]``, meaning

    K (s + a) / ((s + b) (s^2 + 2 z w s + w^2)),

with ``(0)`` a bare ``s`` and ``^n`` a repeated factor.  :func:`parse` turns such a
string (or a rational expression in ``s`` such as ``1/s^2``) into a
:class:`control.TransferFunction`; :func:`format_tf` writes one back.

References
----------
Hess, R. A. and Siwakosit, W., "Assessment of Flight Simulator Fidelity in Multiaxis
Tasks Including Visual Cue Quality", J. Aircraft 38(4), 2001, Tables 1-2.

Examples
--------
>>> import numpy as np
>>> g = parse("100/[0.707,10]")
>>> np.allclose(g.den[0][0], [1.0, 14.14, 100.0])
True
>>> format_tf(parse("22.95(0.4)/(0)"))
'22.95(0.4)/(0)'
"""

from __future__ import annotations

import ast
import re

import control
import numpy as np

__all__ = ["NotationError", "parse", "parse_factors", "format_tf", "parse_rational"]

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_FACTOR = re.compile(
    rf"\(\s*(?P<a>{_NUM})\s*\)|\[\s*(?P<z>{_NUM})\s*,\s*(?P<w>{_NUM})\s*\]"
)
_POWER = re.compile(r"\^\s*(?P<n>\d+)")


class NotationError(ValueError):
    """A shorthand string that does not follow ``K(a)/(b)[z,w]``."""


def _parse_side(text: str, whole: str, side: str) -> tuple[float, np.ndarray]:
    """Parse ``K(a)(b)[z,w]^2`` into (gain, polynomial of the factors)."""
    pos = 0
    text = text.strip()
    gain = 1.0
    m = re.match(rf"\s*({_NUM})", text)
    if m and not text.startswith("("):
        gain = float(m.group(1))
        pos = m.end()
    poly = np.array([1.0])
    n_factors = 0
    while pos < len(text):
        if text[pos].isspace() or text[pos] == "*":
            pos += 1
            continue
        m = _FACTOR.match(text, pos)
        if not m:
            raise NotationError(
                f"shorthand {whole!r}: cannot read the {side} at {text[pos:]!r}; expected "
                "a gain followed by factors '(a)' for (s+a) or '[zeta,omega]' for "
                "s^2+2*zeta*omega*s+omega^2, each optionally '^n'"
            )
        pos = m.end()
        if m.group("a") is not None:
            f = np.array([1.0, float(m.group("a"))])
        else:
            z, w = float(m.group("z")), float(m.group("w"))
            if w <= 0:
                raise NotationError(
                    f"shorthand {whole!r}: second-order factor [{z},{w}] needs omega > 0"
                )
            f = np.array([1.0, 2.0 * z * w, w * w])
        p = _POWER.match(text, pos)
        power = 1
        if p:
            power = int(p.group("n"))
            pos = p.end()
            if power < 1:
                raise NotationError(f"shorthand {whole!r}: factor power must be >= 1")
        for _ in range(power):
            poly = np.polymul(poly, f)
        n_factors += 1
    if n_factors == 0 and m is None:
        raise NotationError(f"shorthand {whole!r}: the {side} is empty")
    return gain, poly


def parse_factors(text: str) -> tuple[float, np.ndarray, np.ndarray]:
    """Return ``(K, num, den)`` with monic factor polynomials for a shorthand string."""
    if not isinstance(text, str) or not text.strip():
        raise NotationError(f"shorthand must be a non-empty string, got {text!r}")
    parts = text.split("/")
    if len(parts) > 2:
        raise NotationError(f"shorthand {text!r}: more than one '/'")
    k, num = _parse_side(parts[0], text, "numerator")
    den = np.array([1.0])
    if len(parts) == 2:
        k_den, den = _parse_side(parts[1], text, "denominator")
        if k_den == 0:
            raise NotationError(f"shorthand {text!r}: denominator gain is zero")
        k = k / k_den
    return k, num, den


def parse_rational(text: str) -> control.TransferFunction:
    """Parse a rational expression in ``s`` such as ``1/s^2`` or ``2*(s+1)/(s**2+3)``.

    Only numbers, ``s``, ``+ - * / ^ **`` and parentheses are accepted (the expression
    is walked as a syntax tree, never evaluated as code).
    """
    expr = text.replace("^", "**")
    try:
        tree = ast.parse(expr, mode="eval")
    except SyntaxError as exc:
        raise NotationError(f"rational expression {text!r} does not parse: {exc.msg}") from None
    s = control.tf("s")

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return float(node.value)
        if isinstance(node, ast.Name) and node.id == "s":
            return s
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = ev(node.operand)
            return -v if isinstance(node.op, ast.USub) else v
        if isinstance(node, ast.BinOp):
            a, b = ev(node.left), ev(node.right)
            if isinstance(node.op, ast.Add):
                return a + b
            if isinstance(node.op, ast.Sub):
                return a - b
            if isinstance(node.op, ast.Mult):
                return a * b
            if isinstance(node.op, ast.Div):
                return a / b
            if isinstance(node.op, ast.Pow) and isinstance(b, float) and b.is_integer() and b >= 0:
                out = 1.0
                for _ in range(int(b)):
                    out = out * a
                return out
        raise NotationError(
            f"rational expression {text!r}: only numbers, s, + - * / and integer powers "
            "are allowed"
        )

    try:
        out = ev(tree)
    except (ZeroDivisionError, ValueError) as exc:
        if isinstance(exc, NotationError):
            raise
        raise NotationError(f"rational expression {text!r} is not a valid transfer function: {exc}") from None
    if isinstance(out, float):
        out = control.tf([out], [1.0])
    return control.tf(out.num[0][0], out.den[0][0])


def parse(text: str) -> control.TransferFunction:
    """Parse shorthand (``K(a)/(b)[z,w]``) or a rational expression in ``s``.

    Parameters
    ----------
    text : str
        ``"22.95(0.4)/(0)"`` is 22.95 (s+0.4)/s; ``"1/s^2"`` is also accepted.

    Returns
    -------
    control.TransferFunction
    """
    if isinstance(text, str) and "s" in text:
        return parse_rational(text)
    k, num, den = parse_factors(text)
    return control.tf(k * num, den)


def _factor_string(roots: np.ndarray, tol: float = 1e-7) -> str:
    roots = list(np.asarray(roots, dtype=complex))
    out = []
    used = [False] * len(roots)
    reals, pairs = [], []
    for i, r in enumerate(roots):
        if used[i]:
            continue
        used[i] = True
        if abs(r.imag) <= tol * max(1.0, abs(r)):
            reals.append(-r.real)
        else:
            j = min(
                (k for k in range(len(roots)) if not used[k]),
                key=lambda k: abs(roots[k] - np.conj(r)),
            )
            used[j] = True
            w = abs(r)
            pairs.append((-r.real / w, w))
    reals.sort()
    pairs.sort(key=lambda p: p[1])

    def fmt(x: float) -> str:
        x = 0.0 if abs(x) < tol else x
        return f"{x:.6g}"

    def power(items, render):
        res, i = [], 0
        while i < len(items):
            n = 1
            while i + n < len(items) and np.allclose(items[i + n], items[i], atol=1e-6):
                n += 1
            res.append(render(items[i]) + (f"^{n}" if n > 1 else ""))
            i += n
        return res

    out += power(reals, lambda a: f"({fmt(a)})")
    out += power(pairs, lambda p: f"[{fmt(p[0])},{fmt(p[1])}]")
    return "".join(out)


def format_tf(tf: control.TransferFunction) -> str:
    """Write a SISO transfer function in shorthand ``K(a)/(b)[z,w]``."""
    if tf.ninputs != 1 or tf.noutputs != 1:
        raise NotationError("format_tf needs a SISO transfer function")
    num = np.trim_zeros(np.atleast_1d(np.asarray(tf.num[0][0], float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(tf.den[0][0], float)), "f")
    if num.size == 0:
        return "0"
    k = num[0] / den[0]
    top = _factor_string(np.roots(num))
    bottom = _factor_string(np.roots(den))
    s = f"{k:.6g}{top}"
    if bottom:
        s += f"/{bottom}"
    return s
