"""Pure-Python evaluation of small CasADi SX Functions (the one-state path of explicit laws).

A CasADi call on one state costs microseconds of Python-to-C overhead even
when the law is a handful of multiplications. :func:`python_law` turns the
instruction list of an SX Function ``a = f(x, p1, p2, ...)`` into a Python
function that runs the *same* operations, in the same order, on Python
floats. The arithmetic is IEEE double in both cases and the elementary
functions (``exp``, ``tanh``, ``pow``, ...) are the C library's in both, so the
result is bit for bit the CasADi result. Operations where Python raises
instead of returning ``inf``/``nan`` (division by zero, a domain error, an
overflow in ``math.exp``) raise ``ArithmeticError`` or ``ValueError``; the caller then
evaluates with CasADi.

Examples
--------
>>> import casadi as ca
>>> x, v = ca.SX.sym("x", 2), ca.SX.sym("v", 2)
>>> F = ca.Function("f", [x, v], [ca.fmin(ca.fmax(v[0] * x[0] + v[1] * ca.tanh(x[1]), -1), 1)])
>>> law = python_law(F)
>>> f = law.bind([0.5, -2.0])
>>> f(np.array([0.3, 0.4])).tolist() == np.asarray(F([0.3, 0.4], [0.5, -2.0])).ravel().tolist()
True
>>> f(np.array([0.3, np.nan])) is None          # a non-finite state: the caller's checks report it
True
"""
from __future__ import annotations

import math
from types import FunctionType

import casadi as ca
import numpy as np

__all__ = ["MAX_INSTRUCTIONS", "SUPPORTED_OPS", "PythonLaw", "python_law"]

#: Laws with more CasADi instructions than this are evaluated by CasADi. The Python translation's
#: time grows with the number of instructions, a buffered CasADi call's hardly at all; the limit
#: sits below where the two meet, with a margin (timings: docs/performance.md, "Controller evaluation").
MAX_INSTRUCTIONS = 200


def _sign(a):
    return -1.0 if a < 0.0 else (1.0 if a > 0.0 else a)       # casadi: sign(±0) = ±0, sign(nan) = nan


def _floor(a):
    return float(math.floor(a))


def _ceil(a):
    return float(math.ceil(a))


# fmin/fmax as CasADi (std::fmin/std::fmax) computes them: a NaN operand loses; on a tie
# (-0.0 against 0.0) the first operand wins.
_BINARY = {
    ca.OP_ADD: "{0} + {1}", ca.OP_SUB: "{0} - {1}", ca.OP_MUL: "{0} * {1}", ca.OP_DIV: "{0} / {1}",
    ca.OP_POW: "_pow({0}, {1})", ca.OP_CONSTPOW: "_pow({0}, {1})", ca.OP_ATAN2: "_atan2({0}, {1})",
    ca.OP_FMOD: "_fmod({0}, {1})", ca.OP_COPYSIGN: "_copysign({0}, {1})",
    ca.OP_FMIN: "({1} if ({1} < {0} or {0} != {0}) else {0})",
    ca.OP_FMAX: "({1} if ({1} > {0} or {0} != {0}) else {0})",
    ca.OP_LT: "(1.0 if {0} < {1} else 0.0)", ca.OP_LE: "(1.0 if {0} <= {1} else 0.0)",
    ca.OP_EQ: "(1.0 if {0} == {1} else 0.0)", ca.OP_NE: "(1.0 if {0} != {1} else 0.0)",
    ca.OP_AND: "(1.0 if ({0} != 0.0 and {1} != 0.0) else 0.0)",
    ca.OP_OR: "(1.0 if ({0} != 0.0 or {1} != 0.0) else 0.0)",
    ca.OP_IF_ELSE_ZERO: "(0.0 if {0} == 0.0 else {1})",
}
_UNARY = {
    ca.OP_NEG: "-{0}", ca.OP_SQ: "{0} * {0}", ca.OP_TWICE: "2.0 * {0}",
    ca.OP_INV: "1.0 / {0}", ca.OP_FABS: "abs({0})", ca.OP_SIGN: "_sign({0})",
    ca.OP_NOT: "(1.0 if {0} == 0.0 else 0.0)", ca.OP_FLOOR: "_floor({0})", ca.OP_CEIL: "_ceil({0})",
    **{getattr(ca, f"OP_{fn.upper()}"): f"_{fn}({{0}})" for fn in (
        "exp", "log", "sqrt", "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh",
        "asinh", "acosh", "atanh", "erf", "log1p", "expm1")},
}
#: CasADi operation codes (``casadi.OP_*``) the translation handles, besides input, output and constants.
SUPPORTED_OPS = frozenset(_BINARY) | frozenset(_UNARY)

_NAMESPACE = {
    "_pow": math.pow, "_atan2": math.atan2, "_fmod": math.fmod, "_copysign": math.copysign,
    "_sign": _sign, "_floor": _floor, "_ceil": _ceil, "_inf": math.inf, "_nan": math.nan,
    **{f"_{fn}": getattr(math, fn) for fn in (
        "exp", "log", "sqrt", "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh",
        "asinh", "acosh", "atanh", "erf", "log1p", "expm1")},
}


def _literal(c: float) -> str:
    if math.isfinite(c):
        return f"({c!r})"                          # repr round-trips every double exactly
    return "_nan" if math.isnan(c) else ("_inf" if c > 0 else "(-_inf)")


class PythonLaw:
    """The Python translation of an SX Function; :meth:`bind` fixes every input but the first.

    Attributes
    ----------
    source : str
        The generated code (readable; one line per CasADi instruction).
    n_states, n_actions : int
        Length of the first input and of the (dense) first output.
    """

    def __init__(self, source: str, n_states: int, n_actions: int, fixed_sizes: tuple[int, ...]):
        self.source, self.n_states, self.n_actions = source, n_states, n_actions
        self._fixed_sizes = fixed_sizes
        ns = dict(_NAMESPACE)
        exec(compile(source, "<kncontrol python law>", "exec"), ns)   # noqa: S102 - our own generated code
        self._code, self._globals = ns["law"].__code__, ns

    def bind(self, *fixed) -> FunctionType:
        """``f(x) -> ndarray (n_actions,)``, or ``None`` if ``x`` has a NaN or inf.

        ``x`` must be a float64 array of shape ``(n_states,)`` (not checked here);
        ``fixed`` are the values of the other inputs, their nonzeros in column-major order
        (for the dense column ``v`` of a policy family: ``v`` itself).
        """
        if len(fixed) != len(self._fixed_sizes):
            raise ValueError(f"the law has {len(self._fixed_sizes)} fixed inputs; got {len(fixed)}")
        values = []
        for k, (vals, size) in enumerate(zip(fixed, self._fixed_sizes)):
            flat = [float(t) for t in np.asarray(vals, dtype=float).ravel(order="F")]
            if len(flat) != size:
                raise ValueError(f"input {k + 1} of the law must have {size} values; got {len(flat)}")
            values += flat
        return FunctionType(self._code, self._globals, "law", tuple(values) + (math.isfinite, np.array))


def python_law(fun: ca.Function, max_instructions: int = MAX_INSTRUCTIONS) -> PythonLaw | None:
    """Translate an SX Function ``a = f(x, p1, ...)`` to Python; ``None`` if it is too large or uses
    an operation without a bit-exact Python counterpart (function calls, ``hypot``, ``remainder``, ...).

    ``x`` must be a dense column; only the first output is translated (densified).
    The inputs ``p1, ...`` are fixed later by :meth:`PythonLaw.bind`.
    """
    if not fun.is_a("SXFunction") or fun.n_out() < 1 or fun.n_instructions() > max_instructions:
        return None
    sizes = [fun.nnz_in(i) for i in range(fun.n_in())]
    sp_x, sp_a = fun.sparsity_in(0), fun.sparsity_out(0)
    if not (sp_x.is_dense() and sp_x.size2() == 1 and sp_a.size2() == 1):
        return None
    n, m = sp_x.size1(), sp_a.size1()
    names = [[f"x{j}" for j in range(n)]] + [[f"p{i}_{j}" for j in range(sizes[i])] for i in range(1, len(sizes))]
    outs: dict[int, str] = {}
    body = []
    for k in range(fun.n_instructions()):
        op, ins, res = fun.instruction_id(k), fun.instruction_input(k), fun.instruction_output(k)
        if op == ca.OP_INPUT:
            body.append(f"w{res[0]} = {names[ins[0]][ins[1]]}")
        elif op == ca.OP_CONST:
            body.append(f"w{res[0]} = {_literal(fun.instruction_constant(k))}")
        elif op == ca.OP_OUTPUT:
            if res[0] == 0:
                body.append(f"a{res[1]} = w{ins[0]}")
                outs[res[1]] = f"a{res[1]}"
        elif op in _BINARY:
            body.append(f"w{res[0]} = " + _BINARY[op].format(f"w{ins[0]}", f"w{ins[1]}"))
        elif op in _UNARY:
            body.append(f"w{res[0]} = " + _UNARY[op].format(f"w{ins[0]}"))
        else:
            return None
    rows = sp_a.row()
    dense = ["0.0"] * m
    for nz, r in enumerate(rows):
        dense[r] = outs.get(nz, "0.0")
    fixed = [nm for group in names[1:] for nm in group]
    xs = names[0]
    finite = " and ".join(f"_isfinite({v})" for v in xs) or "True"
    lines = [f"def law(x, {''.join(v + ', ' for v in fixed)}_isfinite, _array):",
             f"    {', '.join(xs)}{',' if n == 1 else ''} = x.tolist()",
             f"    if not ({finite}):",
             "        return None",
             *("    " + b for b in body),
             f"    return _array([{', '.join(dense)}])"]
    return PythonLaw("\n".join(lines) + "\n", n, m, tuple(sizes[1:]))
