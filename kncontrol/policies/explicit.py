"""Explicit feedback laws: a policy family with fixed parameters, and their export.

Every controller in a comparison answers ``controller(x) -> a``. An
:class:`ExplicitController` is a :class:`kncontrol.protocols.Controller`; it
also exports itself as a CasADi Function, a JSON file that reloads bit for
bit, and C code through CasADi's code generator.

One state (a float64 array of shape ``(n_states,)``, what
:meth:`kncontrol.Plant.simulate` passes) is evaluated by the law's Python
translation (:mod:`kncontrol.policies.pycode`): the family's CasADi
instructions run on Python floats, bit for bit as CasADi runs them, in about a
microsecond. Laws too large for it, or with an operation it does not
translate, use a buffered CasADi call. Batches go through
:meth:`PolicyFamily.eval_unchecked`.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import weakref
from collections.abc import Mapping
from pathlib import Path
from time import perf_counter

import casadi as ca
import numpy as np

from kncontrol._validation import as_batch, check_bool
from kncontrol.exceptions import SolverError
from kncontrol._io import atomic_write
from kncontrol._casadi import safe_name
from kncontrol.protocols import PolicyFamilyType
from kncontrol.policies.pycode import python_law
from kncontrol.policies.stats import LawStats

__all__ = ["ExplicitController", "FORMAT"]

FORMAT = "kncontrol.explicit-controller/1"

_F64 = np.dtype(np.float64)
_EVALUATORS = ("auto", "casadi")
# one Python translation per family, made on its first fixed(), weakly held: it goes with the family
_TRANSLATIONS = weakref.WeakKeyDictionary()


def _translation(family: PolicyFamily):
    """The :class:`~kncontrol.policies.pycode.PythonLaw` of ``family.function``, or None."""
    try:
        return _TRANSLATIONS[family]
    except KeyError:
        law = _TRANSLATIONS[family] = python_law(family.function)
        return law


def _version() -> str:
    from kncontrol import __version__

    return __version__


class ExplicitController:
    """The law ``x -> u(x | v)`` for fixed ``v``.

    Parameters
    ----------
    family : PolicyFamily
        The policy family ``u(x | v)``.
    params : array_like, shape (n_params,)
        The fixed parameters ``v`` (inside ``family.bounds``); kept read-only.
    name : str or None, default=None
        Label; defaults to the family's name.
    metadata : dict or None, default=None
        Free-form JSON-able dict (source, data hash, ...); the toolbox version and
        creation time are added.
    record_times : bool, default=False
        Whether :attr:`stats` keeps each call's wall-clock time (see :class:`LawStats`);
        by default it counts calls only, as timing adds to a one-state call's time.
    evaluator : {"auto", "casadi"}, default="auto"
        How one state is evaluated: ``"auto"`` uses the law's Python translation when
        there is one (:attr:`evaluator_used` says which), ``"casadi"`` always the
        buffered CasADi Function of :meth:`to_casadi`.

    Attributes
    ----------
    n_states, n_actions, name, supports_batch
        As the :class:`~kncontrol.protocols.Controller` protocol says.
    stats : LawStats
        One record per call since the last :meth:`reset` (a batch is one call).

    Examples
    --------
    >>> from kncontrol import PolicyFamily
    >>> c = PolicyFamily.linear(2, [(-1, 1), (-1, 1)]).fixed([-0.546, 0.05], name="lqr")
    >>> c([0.1, -0.2])
    array([-0.0646])
    >>> c([[0.1, -0.2], [0.0, 0.0]]).shape
    (2, 1)

    Several actions: the gain of :meth:`PolicyFamily.linear` row by row.

    >>> K = np.array([[-0.5, 0.1], [0.2, -1.0]])
    >>> c2 = PolicyFamily.linear_around(K, 0.25).fixed(K.ravel())
    >>> x = np.array([0.1, -0.2])
    >>> c2(x).shape, bool(np.allclose(c2(x), K @ x)), bool(np.allclose(np.asarray(c2.to_casadi()(x)).ravel(), K @ x))
    ((2,), True, True)

    It is a :class:`~kncontrol.protocols.Controller`; :attr:`stats` counts the calls.

    >>> from kncontrol.protocols import Controller
    >>> isinstance(c2, Controller), c2.evaluator_used, c2.stats.steps, c2.stats[-1]["rows"]
    (True, 'python', 2, 1)
    >>> c2.reset(); c2.stats.steps
    0
    """

    supports_batch = True

    def __init__(self, family: PolicyFamily, params, name: str | None = None, metadata: dict | None = None, *,
                 record_times: bool = False, evaluator: str = "auto"):
        if not isinstance(family, PolicyFamilyType):
            raise TypeError(f"family must be a PolicyFamily; got {type(family).__name__}")
        if evaluator not in _EVALUATORS:
            raise ValueError(f"evaluator must be one of {list(_EVALUATORS)}; got {evaluator!r}")
        self.family = family
        V = family.check_params(params, "params")
        if V.shape[0] != 1:
            raise ValueError(f"params must be one parameter vector of length {family.n_params} (or one row of shape "
                             f"(1, {family.n_params})); got {V.shape[0]} rows, shape {np.shape(params)}")
        self.params = V[0].copy()
        self.params.flags.writeable = False      # the translation, to_casadi() and the exports all bake it in
        if metadata is not None and not isinstance(metadata, Mapping):
            raise TypeError(f"metadata must be a dict (JSON-able) or None; got {type(metadata).__name__} {metadata!r}")
        self.name = name or family.name
        meta = {"kncontrol_version": _version(),
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
        meta.update(metadata or {})
        self.metadata = meta
        self.stats = LawStats(record_times=check_bool(record_times, "record_times"))
        self._timed = self.stats.record_times
        self._shape = (family.n_states,)
        self._fun: ca.Function | None = None
        self._buffered = None
        law = _translation(family) if evaluator == "auto" else None
        self._fast = None if law is None else law.bind(self.params)

    @property
    def n_states(self) -> int:
        return self.family.n_states

    @property
    def n_actions(self) -> int:
        return self.family.n_actions

    @property
    def evaluator_used(self) -> str:
        """``"python"`` (the law's Python translation) or ``"casadi"``: what evaluates one state."""
        return "casadi" if self._fast is None else "python"

    def reset(self) -> None:
        """Clear :attr:`stats` (an explicit law has no other state)."""
        self.stats.clear()

    def __call__(self, x) -> np.ndarray:
        """Action for one state ``(n_states,)`` -> ``(n_actions,)``, or a batch ``(n, n_states)`` -> ``(n, n_actions)``.

        A NaN or inf in ``x``, or a wrong shape, raises ``ValueError`` naming ``x``.

        Parameters
        ----------
        x : array_like, shape (n_states,) or (n, n_states)
            One state or a batch of states.
        """
        fast = self._fast
        if fast is not None and isinstance(x, np.ndarray) and x.shape == self._shape and x.dtype is _F64:
            t0 = perf_counter() if self._timed else 0.0
            try:
                a = fast(x)                  # None if x has a NaN or inf: the general path reports it
            except (ArithmeticError, ValueError):
                a = self._casadi_one(x)      # 1/0, log(0), exp overflow: CasADi's inf/nan, as exported
            if a is not None:
                stats = self.stats
                stats.calls += 1
                if self._timed:
                    stats.add_time(perf_counter() - t0)
                return a
        return self._call_general(x)

    def _call_general(self, x) -> np.ndarray:
        t0 = perf_counter()
        if isinstance(x, np.ndarray) and x.shape == self._shape and x.dtype is _F64 \
                and all(map(math.isfinite, x.tolist())):
            a, rows = self._casadi_one(x), None
        else:
            X, single = as_batch(x, "x", self.n_states, allow_1d_as="point")
            V = np.broadcast_to(self.params, (X.shape[0], self.params.size))
            A = self.family.eval_unchecked(X, V)
            a, rows = (A[0], None) if single else (A, X.shape[0])
        self.stats.count(perf_counter() - t0, rows)
        return a

    def _casadi_one(self, x: np.ndarray) -> np.ndarray:
        """One finite float64 state ``(n_states,)`` through a zero-copy buffered call of :meth:`to_casadi`."""
        if self._buffered is None:
            # the Function's argument and result live in two numpy arrays (Function.buffer):
            # no DM conversion, which a DM call pays on every call
            xs = ca.SX.sym("x", self.n_states)
            dense = ca.Function("dense", [xs], [ca.densify(self.to_casadi()(xs))])
            buf, run = dense.buffer()
            xin, out = np.zeros(self.n_states), np.zeros(self.n_actions)
            buf.set_arg(0, memoryview(xin))
            buf.set_res(0, memoryview(out))
            self._buffered = (buf, run, xin, out)
        buf, run, xin, out = self._buffered
        xin[:] = x
        run()
        if buf.ret() != 0:
            raise SolverError(f"evaluation of the CasADi Function of {self.name!r} failed at x = {x.tolist()}")
        return out.copy()

    def to_casadi(self, name: str | None = None) -> ca.Function:
        """A CasADi Function ``a = f(x)`` with the parameters baked in as constants.

        Parameters
        ----------
        name : str or None, default=None
            Name of the CasADi Function (defaults to the law's name).

        Examples
        --------
        >>> from models import cstr
        >>> c = cstr.policy_family(3).fixed([-0.5, 0.2, 0.8])
        >>> F = c.to_casadi()
        >>> x = np.array([0.1, -0.2])
        >>> hand = -0.5 * 0.1 + 0.2 * -0.2 + 0.8 * 3 * 0.1 / (3 + 2 * 0.1)
        >>> F.name_in(), bool(np.isclose(float(F(x)), hand)), bool(np.isclose(c(x)[0], hand))
        (['x'], True, True)
        """
        if self._fun is None or name is not None:
            x = ca.SX.sym("x", self.n_states)
            expr = self.family.function(x, ca.DM(self.params))
            fun = ca.Function(safe_name(name or self.name), [x], [expr], ["x"], ["a"])
            if name is not None:
                return fun
            self._fun = fun
        return self._fun

    # ------------------------------------------------------------- JSON I/O
    def to_dict(self) -> dict:
        """A JSON-able description: format tag, family, parameters (also as exact hex), metadata.

        Examples
        --------
        >>> from kncontrol import PolicyFamily
        >>> c = PolicyFamily.linear(2, [(-1, 1), (-1, 1)]).fixed([-0.1, 0.3], metadata={"source": "doc"})
        >>> d = json.loads(json.dumps(c.to_dict()))
        >>> d["format"], d["params"], d["metadata"]["source"]
        ('kncontrol.explicit-controller/1', [-0.1, 0.3], 'doc')
        >>> [float.fromhex(h) for h in d["params_hex"]] == c.params.tolist()
        True
        """
        return {
            "format": FORMAT,
            "name": self.name,
            "family": self.family.to_dict(),
            "params": [float(p) for p in self.params],
            # repr of a float round-trips exactly, so loaded actions are bit-identical
            "params_hex": [float(p).hex() for p in self.params],
            "metadata": self.metadata,
        }

    def save(self, path) -> Path:
        """Write the controller as JSON, atomically (:func:`kncontrol._io.atomic_write`).

        The file is written to a temporary file in the same folder, then renamed over
        ``path``; if anything fails (a full disk, an interrupt, ``path`` a folder) the
        temporary file is removed and ``path`` is left as it was. An ``OSError`` names ``path``.

        Parameters
        ----------
        path : str or path-like
            The JSON file to write.

        Examples
        --------
        >>> import tempfile
        >>> from models import cstr
        >>> c = cstr.policy_family(3).fixed([-0.546, 0.05, 0.1], name="demo")
        >>> path = c.save(Path(tempfile.mkdtemp()) / "demo.json")
        >>> back = ExplicitController.load(path)
        >>> X = np.array([[0.1, -0.2], [-0.25, 0.25]])
        >>> back.name, bool(np.array_equal(back(X), c(X))), back.params.tolist() == c.params.tolist()
        ('demo', True, True)
        """
        path = Path(path)
        text = json.dumps(self.to_dict(), indent=2)        # serialised first: a failure here writes nothing
        try:
            return atomic_write(path, lambda fh: fh.write(text))
        except OSError as exc:       # name the target, not atomic_write's temporary file
            if exc.errno is None:
                raise
            raise type(exc)(exc.errno, f"cannot write the controller file: {exc.strerror}", str(path)) from exc

    @classmethod
    def load(cls, path) -> "ExplicitController":
        """Read a controller written by :meth:`save`; a corrupt or foreign file raises ``ValueError``.

        Parameters
        ----------
        path : str or path-like
            The JSON file.

        Examples
        --------
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> from kncontrol import PolicyFamily
        >>> c = PolicyFamily.linear(2, [(-1, 1), (-1, 1)]).fixed([0.1, -0.7], metadata={"seed": 4})
        >>> back = ExplicitController.load(c.save(folder / "c.json"))
        >>> back.metadata == c.metadata, back.params.tolist()
        (True, [0.1, -0.7])
        >>> _ = (folder / "other.json").write_text('{"format": "something-else"}')
        >>> ExplicitController.load(folder / "other.json")
        Traceback (most recent call last):
            ...
        ValueError: ...other.json is not a kncontrol controller file: expected format 'kncontrol.explicit-controller/1', got 'something-else'
        """
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path} is not a readable kncontrol controller file: {exc}") from exc
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            got = d.get("format") if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"{path} is not a kncontrol controller file: expected format {FORMAT!r}, got {got!r}")
        try:
            family = PolicyFamilyType.from_dict(d["family"])
            params = [float.fromhex(h) for h in d["params_hex"]]
            c = cls(family, params, name=d["name"], metadata=None)
            metadata = d.get("metadata", {})
            if not isinstance(metadata, dict):
                raise TypeError(f"metadata must be a JSON object; got {type(metadata).__name__} {metadata!r}")
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path} is a corrupt kncontrol controller file: {exc}") from exc
        c.metadata = dict(metadata)
        return c

    # ------------------------------------------------------------------ C
    def generate_c(self, directory, name: str | None = None) -> dict:
        """Write ``<name>.c`` and ``<name>.h`` through CasADi codegen.

        The generated entry point is ``int <name>(const casadi_real** arg,
        casadi_real** res, casadi_int* iw, casadi_real* w, int mem)``; the
        header also declares a convenience wrapper
        ``void <name>_eval(const double* x, double* a)``.
        Returns a dict with the paths and the function name.

        Parameters
        ----------
        directory : str or path-like
            Folder the ``.c`` and ``.h`` files are written to.
        name : str or None, default=None
            Name of the C function and of the files (defaults to the law's name).

        Examples
        --------
        >>> import tempfile
        >>> from kncontrol import PolicyFamily
        >>> c = PolicyFamily.linear(2, [(-1, 1), (-1, 1)]).fixed([-0.5, 0.1], name="lqr gain")
        >>> out = c.generate_c(tempfile.mkdtemp())
        >>> out["function"], out["c"].name, out["h"].name, out["c"].exists(), out["h"].exists()
        ('lqr_gain', 'lqr_gain.c', 'lqr_gain.h', True, True)
        >>> "void lqr_gain_eval(const double* x, double* a);" in out["h"].read_text()
        True
        >>> "int lqr_gain(const casadi_real** arg" in out["c"].read_text()
        True
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        fname = safe_name(name or self.name)
        fun = self.to_casadi(fname)
        gen = ca.CodeGenerator(f"{fname}.c", {"with_header": True, "casadi_real": "double",
                                              "casadi_int": "long long int"})
        gen.add(fun)
        wrapper = (
            f"\n/* Convenience wrapper: a = u(x) with the fixed parameters baked in. */\n"
            f"void {fname}_eval(const double* x, double* a) {{\n"
            f"  const double* arg[1]; double* res[1]; long long int iw[{max(fun.sz_iw(), 1)}]; "
            f"double w[{max(fun.sz_w(), 1)}];\n"
            f"  arg[0] = x; res[0] = a;\n"
            f"  {fname}(arg, res, iw, w, 0);\n}}\n")
        gen.add_include("math.h")
        cwd = os.getcwd()
        try:
            os.chdir(directory)
            gen.generate()
        finally:
            os.chdir(cwd)
        c_path, h_path = directory / f"{fname}.c", directory / f"{fname}.h"
        c_path.write_text(c_path.read_text() + wrapper)
        h_path.write_text(h_path.read_text().replace(
            "#ifdef __cplusplus\n} /* extern \"C\" */",
            f"void {fname}_eval(const double* x, double* a);\n\n#ifdef __cplusplus\n}} /* extern \"C\" */", 1))
        return {"c": c_path, "h": h_path, "function": fname,
                "n_states": self.n_states, "n_actions": self.n_actions}

    def __repr__(self) -> str:
        p = ", ".join(f"{v:.4g}" for v in self.params)
        return f"ExplicitController({self.name!r}, family={self.family.name!r}, params=[{p}])"
