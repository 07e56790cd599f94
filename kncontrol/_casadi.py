"""CasADi helpers shared across modules."""
from __future__ import annotations

import numpy as np

__all__ = ["BufferedFunction", "safe_name"]


def safe_name(name: str) -> str:
    """A CasADi/C identifier made from ``name``: alphanumerics kept, runs of others one ``_``.

    Examples
    --------
    >>> safe_name("KN law (3 params)"), safe_name("3-gain")
    ('KN_law_3_params', 'p_3_gain')
    """
    out = "".join(c if c.isalnum() else "_" for c in name).strip("_")
    while "__" in out:
        out = out.replace("__", "_")
    return out if out and out[0].isalpha() else "p_" + out


class BufferedFunction:
    """Zero-copy evaluation of a CasADi Function on preallocated numpy arrays.

    A plain call converts every numpy input to a ``DM`` and back (tens of
    microseconds each), which dominates small MPC problems. Here the
    arguments and results live in column-major arrays ``args[i]``,
    ``res[i]`` of the Function's shapes, bound once through
    :meth:`casadi.Function.buffer`. Outputs are densified.

    Examples
    --------
    >>> import casadi as ca
    >>> x = ca.SX.sym("x", 2)
    >>> f = BufferedFunction(ca.Function("f", [x], [2 * x, ca.sum1(x)]))
    >>> [r.ravel().tolist() for r in f([1.0, 2.0])]
    [[2.0, 4.0], [3.0]]
    """

    def __init__(self, fun):
        import casadi as ca

        sym = ca.SX if fun.is_a("SXFunction") else ca.MX
        ins = [sym.sym(f"i{i}", *fun.size_in(i)) for i in range(fun.n_in())]
        outs = fun.call(ins)
        self.fun = ca.Function(fun.name() + "_dense", ins, [ca.densify(o) for o in outs])
        self._buf, self._eval = self.fun.buffer()
        self.args = [np.zeros(self.fun.size_in(i), order="F") for i in range(self.fun.n_in())]
        self.res = [np.zeros(self.fun.size_out(i), order="F") for i in range(self.fun.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a.T))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r.T))

    def __call__(self, *inputs):
        """Copy ``inputs`` into the argument arrays, evaluate, return the result arrays (not copies)."""
        for a, v in zip(self.args, inputs):
            a[...] = np.reshape(v, a.shape, order="F") if np.ndim(v) < 2 else v
        self._eval()
        if self._buf.ret() != 0:
            from kncontrol._validation import SolverError

            raise SolverError(f"evaluation of CasADi Function {self.fun.name()!r} failed")
        return self.res
