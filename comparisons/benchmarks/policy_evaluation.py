"""Benchmark: Koopman–Nemytskii policy evaluation against the plain dense recursion.

Setup (issue 3): CSTR, m = 1000 closed-loop snapshots, a 45 x 40 = 1800 grid of
linear policies, 50 initial states, horizon 25 (the paper's cost). In the same
run it times

* ``KoopmanNemytskii.evaluate`` (exact reduced recursion, adjoint sweep),
* the same with ``rank=40`` (Nystrom-compressed propagator),
* a plain dense numpy reference, one policy at a time:
  ``alpha^{t+1} = Theta (k_V ∘ (G_XY alpha^t))``, on a subset of policies,

and prints per-policy time ratios (medians of repeats) and relative differences.

Two models are measured: ``paper`` (the paper's 0.5-sparsity scale rule, a
well-conditioned Gram: the exact agreement criterion 1e-9 is meaningful), and
``default`` (leave-one-out scales, condition number ~1e10: two exact
recursions then agree only to ~cond * eps). The rank is the smallest of
40, 80, 160, 320 whose mean cost is within ``--rank-tolerance`` (default 1%) on 64 probe
policies; the reported error is over all 1800 policies. Every evaluation is the lifted operator
recursion (``formulation="lifted"``), the one the dense reference computes. The
JSON headline takes ``speedup``/``max_rel_diff`` from ``paper`` and
``rank_*`` from ``default``; both models' full numbers are under ``models``.

Usage: ``python comparisons/benchmarks/policy_evaluation.py [--json] [--repeats 3] [--ref-policies 50]``
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from comparisons.benchmarks import median_time


def dense_reference(model, cost, V, X0, family):
    """The plain recursion, one policy at a time (observable action cost)."""
    Theta, GXY, Y, Xd, Wd = model.Theta_, model.GXY_, model.Y_, model.X_, model.W_
    KX0 = model.state_kernel_.gram(Xd, X0)
    w = cost.weights()
    out = np.empty((V.shape[0], X0.shape[0]))
    for p, v in enumerate(V):
        kv = model.policy_kernel_.gram(v[None, :], Wd)[0][:, None]
        uY = family(Y, v, check_bounds=False)                  # (m, n_a)
        a0 = family(X0, v, check_bounds=False)
        J = w[0] * (np.einsum("ni,ij,nj->n", X0, cost.Q, X0) + np.einsum("ni,ij,nj->n", a0, cost.R, a0))
        alpha = Theta @ (kv * KX0)
        for t in range(1, cost.horizon + 1):
            x = (Y.T @ alpha).T
            if t < cost.horizon:
                a = (uY.T @ alpha).T
                J += w[t] * (np.einsum("ni,ij,nj->n", x, cost.Q, x) + np.einsum("ni,ij,nj->n", a, cost.R, a))
                alpha = Theta @ (kv * (GXY @ alpha))
            else:
                J += np.einsum("ni,ij,nj->n", x, cost.Qf, x)
        out[p] = J
    return out


LIFTED = dict(formulation="lifted")        # the operator recursion: what the dense reference computes


def measure(name, model, rank_model, cost, V, X0, family, repeats, n_ref):
    model.evaluate(cost, V[:8], X0, **LIFTED)                # warm caches
    rank_model.evaluate(cost, V[:8], X0, **LIFTED)
    t_full, J = median_time(lambda: model.evaluate(cost, V, X0, **LIFTED), repeats)
    t_rank, Jr = median_time(lambda: rank_model.evaluate(cost, V, X0, **LIFTED), repeats)
    idx = np.linspace(0, len(V) - 1, n_ref).astype(int)
    t_ref, Jd = median_time(lambda: dense_reference(model, cost, V[idx], X0, family), max(1, repeats - 1))
    per_full, per_rank, per_ref = t_full / len(V), t_rank / len(V), t_ref / n_ref
    return {
        "model": name, "n_policies": len(V), "n_x0": len(X0), "horizon": cost.horizon, "m": model.n_samples_,
        "condition_number": model.fit_info_.condition_number, "policy_scale": model.fit_info_.input_scale,
        "state_scale": model.fit_info_.state_scale,
        "time_per_policy_s": per_full, "rank_time_per_policy_s": per_rank, "reference_time_per_policy_s": per_ref,
        "speedup": per_ref / per_full, "max_rel_diff": float(np.max(np.abs(J[idx] - Jd) / np.abs(Jd))),
        "rank": rank_model.rank, "rank_speedup": per_ref / per_rank,
        "rank_max_rel_error": float(np.max(np.abs(Jr.mean(1) - J.mean(1)) / np.abs(J.mean(1)))),
        "rank_max_rel_error_per_x0": float(np.max(np.abs(Jr - J) / np.abs(J))),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ref-policies", type=int, default=50)
    ap.add_argument("--rank", type=int, default=40)
    ap.add_argument("--rank-tolerance", type=float, default=0.01,
                    help="the rank ladder stops at the first rank whose mean cost on 64 probe policies is within "
                         "this relative error of the exact recursion (default 0.01, the accuracy goal of the "
                         "scale issue)")
    args = ap.parse_args(argv)

    from kncontrol import KoopmanNemytskii, QuadraticCost, sample_snapshots
    from models import cstr
    from comparisons.engine.registry import BENCHMARKS

    plant, family = cstr.plant(), cstr.policy_family(2)
    data = sample_snapshots(plant, family, 1000, method="uniform", seed=0)
    cost = QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=25)
    X0 = BENCHMARKS["cstr"].initial_states(50, 1)
    g1, g2 = np.meshgrid(np.linspace(-1, 1, 45), np.linspace(-1, 1, 40))
    V = np.column_stack([g1.ravel(), g2.ravel()])
    results = {}
    for name, kw in (("paper", dict(scales="sparsity", regularization=1e-7)), ("default", {})):
        m = KoopmanNemytskii(**kw).fit(data, family=family)
        # the smallest rank (of a doubling ladder) whose mean cost is within the tolerance on 64 probe policies
        probe = V[np.linspace(0, len(V) - 1, 64).astype(int)]
        J_probe = m.evaluate(cost, probe, X0, **LIFTED).mean(1)
        for r in (args.rank, 2 * args.rank, 4 * args.rank, 8 * args.rank):
            mr = KoopmanNemytskii(rank=r, scales="fixed", state_kernel=m.state_kernel_,
                                  policy_kernel=m.policy_kernel_, regularization=m.regularization_).fit(data, family=family)
            if np.max(np.abs(mr.evaluate(cost, probe, X0, **LIFTED).mean(1) / J_probe - 1)) <= args.rank_tolerance:
                break
        results[name] = measure(name, m, mr, cost, V, X0, family, args.repeats, args.ref_policies)
    # headline: exact-path keys from the well-conditioned paper-rule model (where a 1e-9
    # agreement is meaningful), rank keys from the default model (what users get)
    out = {"speedup": results["paper"]["speedup"], "max_rel_diff": results["paper"]["max_rel_diff"],
           "rank_speedup": results["default"]["rank_speedup"],
           "rank_max_rel_error": results["default"]["rank_max_rel_error"]}
    out["models"] = results
    if args.json:
        print(json.dumps(out))
        return
    for r in results.values():
        print(f"[{r['model']}] cond {r['condition_number']:.2e}, policy scale {r['policy_scale']:.3g}: "
              f"evaluate {r['time_per_policy_s'] * 1e3:.2f} ms/policy, dense reference "
              f"{r['reference_time_per_policy_s'] * 1e3:.1f} ms/policy -> speedup {r['speedup']:.1f}x, "
              f"max rel diff {r['max_rel_diff']:.1e}; rank {r['rank']}: {r['rank_time_per_policy_s'] * 1e3:.3f} "
              f"ms/policy -> {r['rank_speedup']:.0f}x, mean-cost rel error {r['rank_max_rel_error']:.1e}")


if __name__ == "__main__":
    main()
