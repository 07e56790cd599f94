"""The Landau–Stuart motivation of the paper's §1.1–1.2 (Fig. 1 and the optimal gain).

``dx/dt = x - 2 x^2 sgn(x) + a`` on ``X = [-1, 1]``.

* **Eigenfunctions.** For a scalar flow ``dx/dt = F(x)``, ``psi(x) = exp(lambda tau(x))``
  with ``tau(x) = int_{x_ref}^x ds / F(s)`` satisfies ``d psi(x_t)/dt = lambda psi``:
  a Koopman eigenfunction with eigenvalue ``lambda`` (here ``-1``). On each interval
  between equilibria we take ``x_ref = +-1`` (or the midpoint for an interval
  between two equilibria) and ``psi(x_ref) = sgn(x_ref)``; ``psi`` is 0 at stable and
  infinite at unstable equilibria (the paper's extended real line). Computed for
  open-loop ``a = -1, 0, 1`` and feedback ``a = -sat(k x)``.
* **Optimal gain.** ``J(k) = E_{x0 ~ U[-1, 1]} int_0^inf (4 x^2 + a^2) dt`` by
  Gauss–Legendre quadrature over ``x0`` (``J`` is even in ``x0``: 48 nodes on
  ``[0, 1]``) and an adaptive ODE solve (``rtol = 1e-10``) of the state with
  the running cost appended, to ``t = 60``; ``k*`` by bounded Brent search
  (``xatol = 1e-6``). The accuracy is checked by repeating with 96 nodes and
  ``t = 120`` and reported.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.integrate import cumulative_trapezoid, solve_ivp
from scipy.optimize import minimize_scalar

from comparisons.engine.outputs import environment, prepare_out, pyplot, write_json

PAPER_K_STAR = 2.34


def vector_field(x, a):
    return x - 2 * x * np.abs(x) + a


def feedback(k):
    return lambda x: -np.clip(k * x, -1.0, 1.0)


def eigenfunction(F, x: np.ndarray, lam: float = -1.0) -> np.ndarray:
    """``psi = sgn(x_ref) exp(lam int_{x_ref}^x ds/F)`` on each interval between sign changes of ``F``."""
    f = F(x)
    psi = np.full_like(x, np.nan)
    sign_change = np.flatnonzero(np.sign(f[:-1]) * np.sign(f[1:]) <= 0)
    cuts = [0] + [i + 1 for i in sign_change] + [len(x)]
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        seg = slice(lo, hi)
        xs, fs = x[seg], f[seg]
        if len(xs) < 2 or np.any(fs == 0):
            continue
        if lo == 0:
            ref = 0                       # the interval touches the box boundary x = -1
        elif hi == len(x):
            ref = len(xs) - 1             # ... or x = +1
        else:
            ref = len(xs) // 2            # an interval between two equilibria: its midpoint
        tau = cumulative_trapezoid(1.0 / fs, xs, initial=0.0)
        tau -= tau[ref]
        with np.errstate(over="ignore"):
            psi[seg] = np.sign(xs[ref]) * np.exp(lam * tau)
    return psi


def cost_of_gain(k: float, nodes: int = 48, t_end: float = 60.0, rtol: float = 1e-10) -> float:
    """``J(k)`` as described in the module docstring."""
    g, w = np.polynomial.legendre.leggauss(nodes)
    x0 = 0.5 * (g + 1.0)          # nodes on [0, 1]; J is even in x0
    w = 0.5 * w

    def rhs(t, z):
        x = z[:nodes]
        a = -np.clip(k * x, -1.0, 1.0)
        return np.concatenate([vector_field(x, a), 4 * x ** 2 + a ** 2])

    sol = solve_ivp(rhs, (0.0, t_end), np.concatenate([x0, np.zeros(nodes)]), method="DOP853",
                    rtol=rtol, atol=1e-13)
    return float(w @ sol.y[nodes:, -1])       # the mean over U[0, 1] equals the mean over U[-1, 1]


def run(out="results/landau-stuart", seed: int = 0, m: int = 0, figures: bool = True, verbose: bool = True) -> dict:
    t0 = time.perf_counter()
    out = prepare_out(out)
    res = minimize_scalar(cost_of_gain, bounds=(1.0, 6.0), method="bounded", options={"xatol": 1e-6})
    k_star, J_star = float(res.x), float(res.fun)
    fine = lambda k: cost_of_gain(k, nodes=96, t_end=120.0, rtol=1e-12)  # noqa: E731
    res_fine = minimize_scalar(fine, bounds=(max(1.0, k_star - 0.5), k_star + 0.5), method="bounded",
                               options={"xatol": 1e-6})
    ks = np.linspace(1.0, 6.0, 26)
    Js = np.array([cost_of_gain(k) for k in ks])
    flat = {f"J({k_star + d:.2f})/J(k*) - 1": cost_of_gain(k_star + d) / J_star - 1 for d in (-0.5, 0.5, 1.0)}
    result = {
        "k_star": k_star, "J_star": J_star, "paper_k_star": PAPER_K_STAR,
        "J_at_paper_k_star": cost_of_gain(PAPER_K_STAR),
        "accuracy_check": {"k_star_refined": float(res_fine.x), "J_star_refined": float(res_fine.fun),
                           "abs_k_difference": abs(float(res_fine.x) - k_star)},
        "flatness": flat, "curve": {"k": ks, "J": Js},
        "method": "Gauss-Legendre (48 nodes on [0,1]) x DOP853 (rtol 1e-10, t=60); Brent, xatol 1e-6; "
                  "checked with 96 nodes, t=120, rtol 1e-12",
        "environment": environment(),
    }
    if figures:
        _figures(out, result)
    result["seconds"] = time.perf_counter() - t0
    write_json(out / "metrics.json", result)
    if verbose:
        print(f"[landau-stuart] k* = {k_star:.4f} (refined {res_fine.x:.4f}; paper {PAPER_K_STAR}), "
              f"J(k*) = {J_star:.6f}, J(2.34) = {result['J_at_paper_k_star']:.6f}; "
              f"wrote {out / 'metrics.json'} ({result['seconds']:.1f} s)")
    return result


def _figures(out, result):
    plt = pyplot()
    x = np.linspace(-1, 1, 4001)
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    for a_val, style in ((-1.0, "-"), (0.0, "--"), (1.0, ":")):
        axs[0].plot(x, eigenfunction(lambda s: vector_field(s, a_val), x), style, label=f"a = {a_val:g}")
    axs[0].set(ylim=(-3, 3), xlabel="x", ylabel="psi(x)", title="eigenfunctions (lambda = -1), open loop")
    axs[0].legend()
    for k in (1.5, 2.0, 3.0, 5.0):
        axs[1].plot(x, eigenfunction(lambda s: vector_field(s, feedback(k)(s)), x), label=f"k = {k:g}")
    axs[1].set(ylim=(-3, 3), xlabel="x", ylabel="psi(x)", title="eigenfunctions (lambda = -1), a = -sat(kx)")
    axs[1].legend()
    axs[2].plot(result["curve"]["k"], result["curve"]["J"])
    axs[2].plot(result["k_star"], result["J_star"], "r*", ms=12, label=f"k* = {result['k_star']:.3f}")
    axs[2].axvline(PAPER_K_STAR, color="gray", ls=":", label="paper 2.34")
    axs[2].set(xlabel="k", ylabel="J(k)", title="J(k) = E int (4x^2 + a^2) dt")
    axs[2].legend()
    fig.tight_layout()
    fig.savefig(out / "landau_stuart.png", dpi=120)
    plt.close(fig)
