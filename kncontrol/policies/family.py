"""Parameterised feedback laws ``u(x | v)`` with a parameter box ``V``.

A :class:`PolicyFamily` is the set of policies a Koopman–Nemytskii model is
learned over and a synthesis searches; fixing ``v`` gives an explicit
controller (:meth:`PolicyFamily.fixed`).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from kncontrol._casadi import safe_name
from kncontrol._validation import as_batch, as_box, check_in_box, check_no_kwargs, check_positive
from kncontrol.policies.explicit import ExplicitController
from kncontrol.protocols import PolicyFamilyType

__all__ = ["PolicyFamily"]


class PolicyFamily:
    """A feedback law ``a = u(x | v)``, ``v`` in the box ``bounds``.

    Parameters
    ----------
    x : casadi.SX
        Column vector of the state symbols.
    v : casadi.SX
        Column vector of the parameter symbols.
    expr : casadi.SX
        Expression of the action (scalar or column).
    bounds : array_like, shape (n_params, 2)
        The parameter box ``V`` as ``(low, high)`` pairs.
    name : str, default="policy"
        A label used in tables and files.
    saturation : array_like or None, default=None
        Action box; if given, ``u`` is clipped to it
        (with ``fmin``/``fmax``, which keep CasADi derivatives finite).

    Examples
    --------
    >>> fam = PolicyFamily.linear(2, bounds=[(-1, 1), (-1, 1)])
    >>> fam([[1.0, 2.0]], [[0.5, -0.25]]).ravel()
    array([0.])
    >>> fam.fixed([-0.5, 0.1])([1.0, 1.0])
    array([-0.4])
    """

    def __init__(self, x, v, expr, bounds, name: str = "policy", saturation=None):
        for sym, nm in ((x, "x"), (v, "v")):
            if not isinstance(sym, ca.SX) or not sym.is_symbolic() or sym.shape[1] != 1:
                raise TypeError(f"{nm} must be a purely symbolic CasADi SX column vector; got {sym!r}")
        if not isinstance(expr, ca.SX):
            try:
                expr = ca.SX(expr)
            except Exception as exc:  # noqa: BLE001
                raise TypeError(f"expr must be a CasADi SX expression in x and v; got {type(expr).__name__}") from exc
        expr = ca.vec(expr)
        free = set(s.name() for s in ca.symvar(expr)) - set(s.name() for s in ca.symvar(ca.vertcat(x, v)))
        if free:
            raise ValueError(f"expr depends on symbols that are neither x nor v: {sorted(free)}")
        self.name = str(name)
        self.bounds = as_box(bounds, "bounds", v.shape[0])
        self.n_states, self.n_params, self.n_actions = x.shape[0], v.shape[0], expr.shape[0]
        self._x, self._v, self._raw = x, v, expr
        self.saturation = None if saturation is None else as_box(saturation, "saturation", self.n_actions)
        if self.saturation is not None:
            lo, hi = ca.DM(self.saturation[:, 0]), ca.DM(self.saturation[:, 1])
            expr = ca.fmin(ca.fmax(expr, lo), hi)
        self.expr = expr
        self.function = ca.Function(f"u_{safe_name(self.name)}", [x, v], [expr], ["x", "v"], ["a"])
        self._maps: dict[int, ca.Function] = {}
        # Laws linear in v, u = Psi(x) v (linear and dictionary families), are
        # evaluated as matrix products of the basis values: no per-pair CasADi call.
        J = ca.jacobian(self._raw, v)
        at_zero = ca.substitute(self._raw, v, ca.SX.zeros(v.shape))
        self.linear_in_params = (self.saturation is None and not ca.depends_on(J, v)
                                 and bool(ca.simplify(at_zero).is_zero()))
        self._basis = ca.Function("basis", [x], [J]) if self.linear_in_params else None
        self._basis_maps: dict[int, ca.Function] = {}

    # ----------------------------------------------------------- constructors
    @classmethod
    def linear(cls, n_states: int, bounds, name: str = "linear", saturation=None, *,
               n_actions: int = 1) -> "PolicyFamily":
        """Linear state feedback ``a = K x`` with the gain ``K`` as parameters.

        The gain is stored row by row: ``a_i = sum_j v[i * n_states + j] x_j``,
        so ``K = v.reshape(n_actions, n_states)`` (numpy's default order) and
        ``n_params = n_actions * n_states``. With one action this is
        ``u(x | v) = v . x``. The law is linear in ``v``, so evaluation takes
        the fast basis path (:attr:`linear_in_params`) unless ``saturation``
        is given.

        Parameters
        ----------
        n_states : int
            Number of states.
        bounds : array_like, shape (n_actions * n_states, 2)
            The gain box, ``n_actions * n_states`` pairs in the order of ``v``.
        name : str, default="linear"
            Name of the family.
        saturation : array_like or None, default=None
            Action box the law is clipped to (``None``: no clipping).
        n_actions : int, default=1
            Number of actions (rows of ``K``).

        Examples
        --------
        >>> fam = PolicyFamily.linear(3, bounds=[(-1, 1)] * 3)
        >>> X = np.array([[0.1, -0.2, 0.3], [1.0, 2.0, -1.0]])
        >>> V = np.array([[0.5, -0.5, 1.0], [0.0, 0.25, -1.0]])
        >>> bool(np.allclose(fam(X, V)[:, 0], np.sum(X * V, axis=1)))
        True
        >>> fam.n_params, fam.n_actions, fam.linear_in_params
        (3, 1, True)

        Two actions: ``v`` is the gain matrix flattened row by row.

        >>> K = np.array([[1.0, -2.0, 0.5], [0.0, 3.0, -1.0]])
        >>> fam2 = PolicyFamily.linear(3, bounds=[(-4, 4)] * 6, n_actions=2)
        >>> bool(np.allclose(fam2(X, K.ravel()), X @ K.T)), fam2.n_params, fam2.linear_in_params
        (True, 6, True)
        """
        n_states = check_positive(n_states, "n_states", integer=True)
        n_actions = check_positive(n_actions, "n_actions", integer=True)
        x, v = ca.SX.sym("x", n_states), ca.SX.sym("v", n_actions * n_states)
        if n_actions == 1:
            expr = ca.dot(v, x)
        else:
            # CasADi reshapes column-major: column i of reshape(v, n_states, n_actions) is row i of K
            expr = ca.mtimes(ca.reshape(v, n_states, n_actions).T, x)
        return cls(x, v, expr, bounds, name=name, saturation=saturation)

    @classmethod
    def linear_around(cls, K0, width, name: str = "linear-around", saturation=None) -> "PolicyFamily":
        """Linear feedback ``a = K x`` with ``K`` in the box ``K0 +- width``.

        Parameters
        ----------
        K0 : array_like, shape (n_actions, n_states), or (n_states,) for one action
            The centre gain in the convention ``a = K0 x`` (python-control's
            ``lqr``/``dlqr`` gain *negated*).
        width : float or array_like shaped like ``K0``
            Absolute half-widths (> 0, finite).
        name : str, default="linear-around"
            As for :meth:`linear`.
        saturation : array_like or None, default=None
            As for :meth:`linear`.

        Returns
        -------
        PolicyFamily
            :meth:`linear` with ``n_actions`` rows; the box is ``K0 +- width``
            flattened row by row, so ``family.fixed(K0.ravel())`` is the law ``a = K0 x``.

        Examples
        --------
        >>> K0 = np.array([[-1.0, 0.5], [0.25, -2.0]])
        >>> fam = PolicyFamily.linear_around(K0, 0.5 * np.abs(K0))
        >>> fam.bounds.tolist()
        [[-1.5, -0.5], [0.25, 0.75], [0.125, 0.375], [-3.0, -1.0]]
        >>> x = np.array([0.2, -0.4])
        >>> bool(np.allclose(fam.fixed(K0.ravel())(x), K0 @ x))
        True
        >>> PolicyFamily.linear_around([-1.0, 0.5], 0.0)
        Traceback (most recent call last):
            ...
        ValueError: width must be > 0 in every entry; got 0.0 at index (0, 0) (width shaped like K0 (1, 2), or a scalar)
        """
        try:
            K = np.asarray(K0, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"K0 must be a numeric gain matrix (n_actions, n_states); got {type(K0).__name__}") from exc
        if K.ndim == 1:
            K = K[None, :]
        if K.ndim != 2 or K.size == 0:
            raise ValueError(f"K0 must have shape (n_actions, n_states) or (n_states,); got shape {np.shape(K0)}")
        if not np.all(np.isfinite(K)):
            raise ValueError(f"K0 must be finite; got {K.tolist()}")
        try:
            W = np.asarray(width, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"width must be a number or an array shaped like K0; got {type(width).__name__}") from exc
        if W.ndim == 0:
            W = np.full(K.shape, float(W))
        elif W.shape == K.shape or (K.shape[0] == 1 and W.shape == (K.shape[1],)):
            W = W.reshape(K.shape)
        else:
            raise ValueError(f"width must be a scalar or shaped like K0 {K.shape}; got shape {W.shape}")
        bad = np.argwhere(~np.isfinite(W) | ~(W > 0))
        if bad.size:
            i = tuple(int(j) for j in bad[0])
            raise ValueError(f"width must be > 0 in every entry; got {float(W[i])!r} at index {i} "
                             f"(width shaped like K0 {K.shape}, or a scalar)")
        k, w = K.ravel(), W.ravel()
        bounds = np.column_stack([k - w, k + w])
        return cls.linear(K.shape[1], bounds, name=name, saturation=saturation, n_actions=K.shape[0])

    @classmethod
    def dictionary(cls, x, basis_exprs, bounds, name: str = "dictionary", saturation=None) -> "PolicyFamily":
        """``u(x | v) = sum_j v_j psi_j(x)`` for a list of CasADi basis expressions.

        Parameters
        ----------
        x : casadi.SX
            Column vector of the state symbols.
        basis_exprs : list of casadi.SX
            The basis expressions ``psi_j(x)``, one per parameter.
        bounds : array_like, shape (n_params, 2)
            Parameter box, one ``(low, high)`` row per basis function.
        name : str, default="dictionary"
            Name of the family.
        saturation : array_like or None, default=None
            Action box the law is clipped to (``None``: no clipping).

        Examples
        --------
        The CSTR's three-parameter family against its formula:

        >>> x = ca.SX.sym("x", 2)
        >>> fam = PolicyFamily.dictionary(x, [x[0], x[1], 3 * x[0] / (3 + 2 * x[0])], [(-1, 1)] * 3)
        >>> X = np.array([[0.1, -0.2], [-0.25, 0.2]])
        >>> v = np.array([-0.5, 0.2, 0.8])
        >>> hand = v[0] * X[:, 0] + v[1] * X[:, 1] + v[2] * 3 * X[:, 0] / (3 + 2 * X[:, 0])
        >>> bool(np.allclose(fam(X, v)[:, 0], hand))
        True
        """
        if not isinstance(basis_exprs, (list, tuple)):
            raise TypeError(f"basis_exprs must be a list of CasADi SX expressions in x; got "
                            f"{type(basis_exprs).__name__} {basis_exprs!r}")
        basis = []
        for j, b in enumerate(basis_exprs):
            real = isinstance(b, (int, float, np.integer, np.floating)) and not isinstance(b, (bool, np.bool_))
            if not (isinstance(b, (ca.SX, ca.DM)) or real):
                raise TypeError(f"basis_exprs[{j}] must be a CasADi SX expression in x (or a real constant); "
                                f"got {type(b).__name__} {b!r}")
            basis.append(ca.SX(b))
        if not basis:
            raise ValueError("basis_exprs must hold at least one expression; got none")
        v = ca.SX.sym("v", len(basis))
        expr = sum(v[j] * basis[j] for j in range(len(basis)))
        return cls(x, v, expr, bounds, name=name, saturation=saturation)

    def with_saturation(self, saturation) -> "PolicyFamily":
        """The same family with actions clipped to ``saturation``.

        Parameters
        ----------
        saturation : array_like or None
            Action box, one ``(low, high)`` row per action (``None``: no clipping).

        Examples
        --------
        >>> fam = PolicyFamily.linear(1, bounds=[(-10, 10)])
        >>> sat = fam.with_saturation([(-1, 1)])
        >>> X = np.array([[-0.5], [0.05], [0.5]])
        >>> bool(np.allclose(sat(X, [4.0]), np.clip(fam(X, [4.0]), -1, 1)))
        True
        >>> sat(X, [4.0]).ravel().tolist(), fam.saturation is None
        ([-1.0, 0.2, 1.0], True)
        """
        return PolicyFamily(self._x, self._v, self._raw, self.bounds, name=self.name, saturation=saturation)

    def with_bounds(self, bounds) -> "PolicyFamily":
        """The same laws over another parameter box (e.g. a trust region of a refinement round).

        Parameters
        ----------
        bounds : array_like, shape (n_params, 2)
            The new parameter box.

        Examples
        --------
        >>> fam = PolicyFamily.linear(2, bounds=[(-1, 1), (-1, 1)])
        >>> sub = fam.with_bounds([(-0.5, 0.0), (0.0, 0.25)])
        >>> sub.bounds.tolist(), bool(np.array_equal(sub([[1.0, 2.0]], [-0.5, 0.25]), fam([[1.0, 2.0]], [-0.5, 0.25])))
        ([[-0.5, 0.0], [0.0, 0.25]], True)
        """
        return PolicyFamily(self._x, self._v, self._raw, bounds, name=self.name, saturation=self.saturation)

    # -------------------------------------------------------------- checking
    def check_params(self, v, name: str = "v", on_violation: str = "error") -> np.ndarray:
        """Validate parameters: shape ``(n, n_params)`` and inside ``bounds``.

        Parameters
        ----------
        v : array_like
            Parameters, ``(n, n_params)`` or ``(n_params,)``.
        name : str, default="v"
            Name of the argument in messages.
        on_violation : str, default="error"
            What a parameter outside ``bounds`` does: ``"error"``, ``"warn"`` or ``"ignore"``.

        Examples
        --------
        >>> fam = PolicyFamily.linear(2, bounds=[(-1, 1), (0, 2)])
        >>> fam.check_params([0.5, 2.0]).tolist()        # one point becomes a batch of one
        [[0.5, 2.0]]
        >>> fam.check_params([[0.5, 2.5]])
        Traceback (most recent call last):
            ...
        ValueError: v has 1 of 1 rows outside the box [[-1.0, 1.0], [0.0, 2.0]]; first offending row 0: [0.5, 2.5]
        """
        V, _ = as_batch(v, name, self.n_params, allow_1d_as="point")
        check_in_box(V, self.bounds, name, on_violation, tol=1e-9)
        return V

    # ------------------------------------------------------------ evaluation
    def _mapped(self, n: int) -> ca.Function:
        f = self._maps.get(n)
        if f is None:
            if len(self._maps) > 32:
                self._maps.clear()
            f = self.function.map(n, "serial") if n > 1 else self.function
            self._maps[n] = f
        return f

    def __call__(self, x, v, check_bounds: bool = True) -> np.ndarray:
        """Actions for paired batches ``(x_i, v_i)``: shape ``(n, n_actions)``.

        A single ``v`` (shape ``(n_params,)``) is broadcast to every ``x``.

        Parameters
        ----------
        x : array_like, shape (n, n_states) or (n_states,)
            States.
        v : array_like, shape (n, n_params) or (n_params,)
            Parameters, one row per state or one for all.
        check_bounds : bool, default=True
            Raise ``ValueError`` for parameters outside ``bounds`` (``False``: evaluate them anyway).
        """
        X, _ = as_batch(x, "x", self.n_states, allow_1d_as="point")
        V = self.check_params(v, on_violation="error" if check_bounds else "ignore")
        if V.shape[0] == 1 and X.shape[0] > 1:
            V = np.repeat(V, X.shape[0], axis=0)
        if V.shape[0] != X.shape[0]:
            raise ValueError(f"x and v must have the same number of rows; got {X.shape[0]} and {V.shape[0]}")
        return self.eval_unchecked(X, V)

    def basis_values(self, X: np.ndarray) -> np.ndarray:
        """``Psi(x)`` for a law ``u = Psi(x) v`` linear in ``v``: shape ``(n, n_actions, n_params)``.

        Parameters
        ----------
        X : ndarray
            States, ``(n, n_states)``.

        Examples
        --------
        >>> x = ca.SX.sym("x", 2)
        >>> fam = PolicyFamily.dictionary(x, [x[0], x[0] * x[1]], [(-1, 1)] * 2)
        >>> X = np.array([[0.5, -2.0], [1.0, 3.0]])
        >>> Psi = fam.basis_values(X)
        >>> Psi.shape, Psi[:, 0].tolist()            # [x0, x0 * x1] row by row
        ((2, 1, 2), [[0.5, -1.0], [1.0, 3.0]])
        >>> v = np.array([0.3, -0.7])
        >>> bool(np.allclose(Psi @ v, [np.asarray(fam.function(xi, v)).ravel() for xi in X]))
        True
        """
        if not self.linear_in_params:
            raise ValueError(f"family {self.name!r} is not linear in its parameters")
        n = X.shape[0]
        f = self._basis_maps.get(n)
        if f is None:
            if len(self._basis_maps) > 32:
                self._basis_maps.clear()
            f = self._basis.map(n, "serial") if n > 1 else self._basis
            self._basis_maps[n] = f
        out = np.asarray(f(X.T))                     # (n_actions, n * n_params)
        return out.reshape(self.n_actions, n, self.n_params).transpose(1, 0, 2)

    def eval_unchecked(self, X: np.ndarray, V: np.ndarray) -> np.ndarray:
        """Paired evaluation on validated ``(n, n_states)``, ``(n, n_params)`` arrays.

        Parameters
        ----------
        X : ndarray
            Validated states, ``(n, n_states)``.
        V : ndarray
            Validated parameters, ``(n, n_params)``.
        """
        if self.linear_in_params:
            return np.einsum("nap,np->na", self.basis_values(X), V)
        out = self._mapped(X.shape[0])(X.T, V.T)
        return np.asarray(out).reshape(self.n_actions, -1).T

    def outer(self, x, v) -> np.ndarray:
        """Actions on the outer product: shape ``(n_v, n_x, n_actions)``.

        Parameters
        ----------
        x : array_like, shape (n_x, n_states)
            States.
        v : array_like, shape (n_v, n_params)
            Parameters.

        Examples
        --------
        The tank's family ``tanh(10^v x)`` (not linear in ``v``):

        >>> from models import tank
        >>> fam = tank.policy_family()
        >>> X, V = np.array([[-1.0], [0.1], [0.5]]), np.array([[-1.0], [0.0]])
        >>> U = fam.outer(X, V)
        >>> U.shape
        (2, 3, 1)
        >>> bool(np.allclose(U[..., 0], np.tanh(10.0 ** V * X.T)))
        True
        """
        X, _ = as_batch(x, "x", self.n_states, allow_1d_as="point")
        V = self.check_params(v)
        return self.outer_unchecked(X, V)

    def outer_unchecked(self, X: np.ndarray, V: np.ndarray) -> np.ndarray:
        """:meth:`outer` on validated arrays.

        Parameters
        ----------
        X : ndarray
            Validated states, ``(n_x, n_states)``.
        V : ndarray
            Validated parameters, ``(n_v, n_params)``.
        """
        nx, nv = X.shape[0], V.shape[0]
        if self.linear_in_params:
            return np.einsum("xap,vp->vxa", self.basis_values(X), V)
        out = self.eval_unchecked(np.tile(X, (nv, 1)), np.repeat(V, nx, axis=0))
        return out.reshape(nv, nx, self.n_actions)

    def fixed(self, v, name: str | None = None, metadata: dict | None = None, **options):
        """The explicit controller ``x -> u(x | v)`` for fixed parameters ``v``.

        ``options`` are :class:`~kncontrol.ExplicitController`'s keywords
        ``record_times`` and ``evaluator``.

        Parameters
        ----------
        v : array_like, shape (n_params,)
            The fixed parameters.
        name : str or None, default=None
            Name of the law.
        metadata : dict or None, default=None
            Free-form information kept with the law.
        **options
            ``record_times`` and ``evaluator`` of :class:`~kncontrol.ExplicitController`.

        Examples
        --------
        >>> fam = PolicyFamily.linear(2, bounds=[(-1, 1), (-1, 1)])
        >>> ctrl = fam.fixed([-0.5, 0.25], name="k")
        >>> X = np.array([[0.2, -0.4], [1.0, 1.0]])
        >>> bool(np.allclose(ctrl(X), fam(X, [-0.5, 0.25]))), ctrl(np.array([0.2, -0.4])).tolist()
        (True, [-0.2])
        """
        check_no_kwargs(options, "PolicyFamily.fixed", allowed=("record_times", "evaluator"))
        return ExplicitController(self, v, name=name, metadata=metadata, **options)

    # --------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        """A JSON-able description: the CasADi Function serialised, bounds, name.

        Examples
        --------
        >>> import json
        >>> fam = PolicyFamily.linear(2, bounds=[(-1, 1), (-2, 2)], saturation=[(-0.5, 0.5)])
        >>> d = json.loads(json.dumps(fam.to_dict()))
        >>> d["name"], d["bounds"], d["saturation"], d["n_params"]
        ('linear', [[-1.0, 1.0], [-2.0, 2.0]], [[-0.5, 0.5]], 2)
        """
        raw = ca.Function("u_raw", [self._x, self._v], [self._raw])
        return {
            "name": self.name,
            "bounds": self.bounds.tolist(),
            "saturation": None if self.saturation is None else self.saturation.tolist(),
            "casadi": raw.serialize(),
            "n_states": self.n_states,
            "n_params": self.n_params,
            "n_actions": self.n_actions,
            "expression": str(self._raw),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyFamily":
        """Rebuild a family from :meth:`to_dict` output; a bad description raises ``ValueError``.

        Parameters
        ----------
        d : dict
            The output of :meth:`to_dict`.

        Examples
        --------
        >>> import json
        >>> from models import cstr
        >>> fam = cstr.policy_family(3)
        >>> back = PolicyFamily.from_dict(json.loads(json.dumps(fam.to_dict())))
        >>> X = np.array([[0.1, -0.2], [-0.25, 0.2]])
        >>> v = [-0.5, 0.2, 0.8]
        >>> back.name, bool(np.array_equal(back(X, v), fam(X, v)))
        ('rational-3', True)
        """
        try:
            raw = ca.Function.deserialize(d["casadi"])
            n_states = check_positive(d["n_states"], "n_states", integer=True)
            n_params = check_positive(d["n_params"], "n_params", integer=True)
            x, v = ca.SX.sym("x", n_states), ca.SX.sym("v", n_params)
            expr = raw(x, v)
            fam = cls(x, v, expr, d["bounds"], name=d["name"], saturation=d.get("saturation"))
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"not a valid policy family description: {exc}") from exc
        if "n_actions" in d and d["n_actions"] != fam.n_actions:
            raise ValueError(f"not a valid policy family description: n_actions is {d['n_actions']!r} but the "
                             f"expression has {fam.n_actions} actions")
        return fam

    def __repr__(self) -> str:
        return (f"PolicyFamily({self.name!r}, u = {self._raw}, n_params={self.n_params}, "
                f"bounds={self.bounds.tolist()})")


PolicyFamilyType.register_family(PolicyFamily)
