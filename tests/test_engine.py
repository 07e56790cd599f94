"""The benchmark engine on plants it has never seen: a user's file, skipped and failed rows, regret, columns, targets."""
import csv
import io
import json
import subprocess
import sys
import textwrap
from contextlib import redirect_stderr, redirect_stdout

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from kncontrol import Plant, PolicyFamily, QuadraticCost
from comparisons import BENCHMARKS, Benchmark, ComparisonRow, Strategy, compare
from comparisons.engine.targets import BenchmarkTargetError, load_target
from comparisons.engine.rows import COLUMNS, row_json, write_csv

# A four-state plant that is not in models/: two carts on a rail coupled by a hardening spring, the force
# acting on the first cart. Its family is a box of linear gains about the plant's discrete LQR gain.
USER_FILE = '''
import casadi as ca
import numpy as np

from kncontrol import Plant, PolicyFamily, QuadraticCost
from kncontrol.control import lqr_gain
from comparisons import Benchmark


def two_carts():
    x, a = ca.SX.sym("x", 4), ca.SX.sym("a")
    stretch = x[2] - x[0]
    spring = stretch + 0.5 * stretch ** 3
    rhs = ca.vertcat(x[1], spring - 0.2 * x[1] + a, x[3], -spring - 0.2 * x[3])
    plant = Plant.continuous(x, a, rhs, dt=0.1, x_bounds=[(-1.0, 1.0)] * 4, a_bounds=(-3.0, 3.0),
                             name="two_carts", substeps=2)
    cost = QuadraticCost.create(4, 1, Q=1.0, R=0.1, Qf=5.0, horizon=15)
    K, _, _ = lqr_gain(plant, cost.Q, cost.R, kind="discrete")
    family = PolicyFamily.linear_around(-K, 0.5 * np.abs(K) + 0.05, name="lqr-box")
    return Benchmark(plant, cost, {"box": family}, [(-0.3, 0.3)] * 4, orbits=2, steps=8, m=150)


def not_a_benchmark():
    return 42
'''


@pytest.fixture(scope="module")
def user_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("user") / "my_bench.py"
    path.write_text(USER_FILE)
    return path


def run_main(argv):
    """``kncontrol.cli.main(argv)`` in this process: ``(exit status, stdout, stderr)``."""
    from kncontrol.cli import main

    out, err = io.StringIO(), io.StringIO()
    try:
        with redirect_stdout(out), redirect_stderr(err):
            code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    return code, out.getvalue(), err.getvalue()


# ------------------------------------------------------------------ a user's file, end to end
def test_user_file_four_state_plant_runs_every_default_row(user_file, tmp_path):
    """``kncontrol compare my_bench.py:two_carts``: every default row, peers included, runs (none crashed),
    and the discrete LQR row is the hand simulation of python-control's gain."""
    import control

    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "kncontrol.cli", "compare", f"{user_file}:two_carts", "--out", str(out),
                        "--candidates", "32", "--no-figures"], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    rows = {s["key"]: s for s in res["strategies"]}
    assert [k for k, s in rows.items() if s["error"] is not None] == [], {k: s["error"] for k, s in rows.items()}
    assert [k for k, s in rows.items() if s["skipped"]] == []
    assert {"kn_synthesis_box", "ol_synthesis_box", "koopman_mpc", "nmpc_do_mpc", "sindy_tuned", "edmdc_mpc",
            "direct_cma"} <= set(rows)
    bench = load_target(f"{user_file}:two_carts")
    lin = bench.plant.linearize()
    K, _, _ = control.dlqr(lin.A, lin.B, np.eye(4), 0.1 * np.eye(1))
    hand = []
    for x in np.array(res["initial_states"]):
        c = 0.0
        for _ in range(9):                    # steps + 1 controller calls, as the table
            a = bench.plant.clip_actions(-(np.asarray(K) @ x))
            c += x @ x + 0.1 * a @ a
            x = bench.plant.step(x, a)
        hand.append(c)
    np.testing.assert_allclose(rows["lqr_discrete"]["cost"], np.exp(np.mean(np.log(hand))), rtol=1e-9)
    assert rows["kn_synthesis_box"]["data"] == "150 closed-loop snapshots"


def test_user_file_through_the_cli_with_a_key_list(user_file, tmp_path):
    code, stdout, _ = run_main(["compare", f"{user_file}:two_carts", "--strategies", "lqr,lqr_discrete",
                                "--out", str(tmp_path), "--no-figures", "--workers", "1"])
    assert code == 0
    assert "`lqr_discrete`" in stdout and (tmp_path / "table.md").is_file()
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["benchmark"] == "two_carts" and [s["key"] for s in res["strategies"]] == ["lqr", "lqr_discrete"]


@pytest.mark.parametrize("target, message", [
    ("missing.py:bench", "benchmark file 'missing.py' does not exist"),
    ("{file}:nope", "has no function 'nope' (it defines not_a_benchmark, two_carts)"),
    ("{file}:not_a_benchmark", "benchmark function 'not_a_benchmark' of '{file}' returned a int; expected a "
                               "comparisons.Benchmark"),
    ("{file}", "expected path/to/file.py:function (the function that returns the Benchmark is missing)"),
    ("{file}:1x", "'1x' is not a function name"),
    ("{broken}:f", "benchmark file '{broken}' could not be loaded: SyntaxError"),
    ("tankk", "benchmark: unknown name 'tankk'"),
])
def test_bad_targets_give_one_line_usage_errors(user_file, target, message, tmp_path):
    broken = tmp_path / "broken.py"
    broken.write_text("def f(:\n")
    fill = dict(file=str(user_file), broken=str(broken))
    code, _, err = run_main(["compare", target.format(**fill), "--out", str(tmp_path / "o")])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert lines[-1].startswith("kncontrol compare: error: ") and message.format(**fill) in lines[-1], lines[-1]
    with pytest.raises(BenchmarkTargetError, match="benchmark"):
        load_target(target.format(**fill))


def test_list_and_missing_target():
    code, out, _ = run_main(["compare", "--list"])
    assert code == 0 and [ln.split()[0] for ln in out.splitlines()[:len(BENCHMARKS)]] == list(BENCHMARKS)
    code, _, err = run_main(["compare"])
    assert code == 2 and "benchmark: expected a registered name (see --list)" in err


# ------------------------------------------------------------------ skipped and failed rows
def _scalar_benchmark(**kw):
    """x+ = 0.9 x + 0.5 a (discrete), cost x^2 + a^2, family a = v x with v in [-1.6, 0]."""
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    plant = Plant.discrete(x, a, 0.9 * x + 0.5 * a, x_bounds=(-2, 2), a_bounds=(-50, 50), name="scalar")
    fam = PolicyFamily.linear(1, bounds=[(-1.6, 0.0)], name="gain")
    args = dict(plant=plant, cost=QuadraticCost.create(1, 1, Q=1.0, R=1.0, horizon=10),
                families={"gain": fam}, x0_box=[(-1.0, 1.0)], orbits=3, steps=6, m=60)
    return Benchmark(**{**args, **kw})


def test_regret_and_costs_against_the_closed_form():
    """On x+ = (0.9 + 0.5 v) x the orbit cost is (1 + v^2) x0^2 sum_t rho^(2t): the row's cost, the family's
    optimum and the regret of the discrete LQR row against closed forms (scalar Riccati, a 1-D minimisation)."""
    b = _scalar_benchmark()
    res = compare(b, ["lqr_discrete", "lqr"], workers=1, progress=False)
    lqr_row = res.row("lqr_discrete")
    # scalar discrete Riccati: P = 1 + 0.81 P - (0.45 P)^2 / (1 + 0.25 P), K = 0.45 P / (1 + 0.25 P)
    from scipy.optimize import brentq

    P = brentq(lambda P: 1 + 0.81 * P - (0.45 * P) ** 2 / (1 + 0.25 * P) - P, 1.0, 100.0, xtol=1e-15)
    v = -0.45 * P / (1 + 0.25 * P)
    x0sq = res.initial_states[:, 0] ** 2

    def J(v):                                     # mean orbit cost of a = v x over steps + 1 = 7 stages
        rho = 0.9 + 0.5 * v
        return (1 + v * v) * np.mean(x0sq) * sum(rho ** (2 * t) for t in range(7))

    assert lqr_row.params == pytest.approx([v], rel=1e-9)
    rho = 0.9 + 0.5 * v
    orbit = (1 + v * v) * x0sq * sum(rho ** (2 * t) for t in range(7))
    np.testing.assert_allclose(lqr_row.orbit_costs, orbit, rtol=1e-12)
    assert lqr_row.cost == pytest.approx(np.exp(np.mean(np.log(orbit))), rel=1e-12)
    best = minimize_scalar(J, bounds=(-1.6, 0.0), method="bounded", options={"xatol": 1e-10})
    assert res.artefacts["best_gain"]["cost"] == pytest.approx(best.fun, rel=1e-9)
    assert lqr_row.regret == pytest.approx(J(v) / best.fun - 1, rel=1e-6, abs=1e-10)
    assert lqr_row.family == "gain"
    # the plant is discrete-time: the continuous LQR row is skipped, with the reason, not an error
    cont = res.row("lqr")
    assert cont.status == "skipped" and "discrete-time" in cont.reason and cont.error is None
    assert lqr_row.cost_vs_lqr == 1.0            # cost / LQR falls back on the discrete row


def test_skipped_rows_without_a_family_and_a_failed_row(tmp_path):
    """No family: the synthesis rows are skipped, every regret is None. A strategy whose build raises is a
    failed row; one that finds it cannot apply is skipped; the others run."""
    from comparisons.engine.strategies import StrategyNotApplicable, true_model_rows

    b = _scalar_benchmark(families={})
    res = compare(b, ["lqr_discrete", "kn_synthesis", "ol_synthesis", "linear_mpc_osqp"], workers=1,
                  progress=False, out=tmp_path / "nofam", figures=False)
    for k in ("kn_synthesis", "ol_synthesis"):
        assert res.row(k).status == "skipped" and res.row(k).reason == "the benchmark has no policy family"
    assert all(r.regret is None for r in res.rows)
    assert res.row("linear_mpc_osqp").cost == pytest.approx(res.row("lqr_discrete").cost, rel=1e-4)
    md = (tmp_path / "nofam" / "table.md").read_text()
    assert "skipped: the benchmark has no policy family" in md and "Skipped rows:" in md

    def boom(art, bench, settings):
        raise RuntimeError("no controller today")

    def not_here(art, bench, settings):
        raise StrategyNotApplicable("needs a plant with two actions")

    custom = [s for s in true_model_rows() if s.key == "lqr_discrete"] + [
        Strategy("boom", "Exploding strategy", boom), Strategy("not_here", "Inapplicable", not_here)]
    b2 = _scalar_benchmark(strategies=custom)
    res = compare(b2, workers=2, progress=False, out=tmp_path / "custom", figures=False)   # runs in this process
    assert res.row("boom").status == "failed" and res.row("boom").error == "RuntimeError: no controller today"
    assert res.row("not_here").status == "skipped" and res.row("not_here").reason == "needs a plant with two actions"
    assert res.row("lqr_discrete").status == "ok"
    assert any("cannot be sent to worker processes" in ln for ln in res.log)
    rows = list(csv.DictReader(io.StringIO((tmp_path / "custom" / "table.csv").read_text())))
    assert [r["status"] for r in rows] == ["ok", "failed", "skipped"]
    assert rows[1]["error"] == "RuntimeError: no controller today" and rows[2]["reason"] == "needs a plant with two actions"


def test_do_mpc_row_skipped_for_a_discounted_cost():
    b = _scalar_benchmark(cost=QuadraticCost.create(1, 1, Q=1.0, R=1.0, horizon=10, discount=0.9))
    res = compare(b, ["nmpc_do_mpc"], workers=1, progress=False, regret=False)
    assert res.row("nmpc_do_mpc").status == "skipped" and "undiscounted" in res.row("nmpc_do_mpc").reason


# ------------------------------------------------------------------ one column list
def test_csv_json_and_markdown_come_from_one_column_list(tmp_path):
    b = _scalar_benchmark()
    res = compare(b, ["lqr_discrete", "linear_mpc_osqp", "lqr"], workers=1, progress=False, out=tmp_path,
                  figures=False)
    rows = list(csv.DictReader(io.StringIO((tmp_path / "table.csv").read_text())))
    assert list(rows[0]) == ["key"] + [c.csv for c in COLUMNS if c.csv and not c.paper and c.field != "key"]
    data = json.loads((tmp_path / "results.json").read_text())["strategies"]
    for r, c, j in zip(res.rows, rows, data):
        assert j == json.loads(json.dumps(row_json(r)))
        for field in ("cost", "regret", "cost_vs_best", "time_per_step_s"):
            value = getattr(r, field)
            assert (c[field] == "" and value is None) or float(c[field]) == value
    head = (tmp_path / "table.md").read_text().splitlines()[0]
    assert head == "| " + " | ".join(c.md for c in COLUMNS if c.md and not c.paper) + " |"
    df = res.table()
    assert list(df.index) == ["lqr", "lqr_discrete", "linear_mpc_osqp"]          # table order
    assert df.loc["lqr_discrete", "cost"] == res.row("lqr_discrete").cost
    assert ComparisonRow("k", "n", error="x").status == "failed" and res.row("lqr")["skipped"] is True


# ------------------------------------------------------------------ validation
def test_benchmark_arguments_are_checked():
    good = dict(plant=BENCHMARKS["cstr"].plant, cost=BENCHMARKS["cstr"].cost, families={}, x0_box=[(-0.2, 0.2)] * 2)
    with pytest.raises(ValueError, match=r"family names must be letters, digits and '_'.*got 'a b'"):
        Benchmark(**{**good, "families": {"a b": BENCHMARKS["cstr"].families["2"]}})
    with pytest.raises(ValueError, match=r"x0_box \(its corners\) has 1 of 2 rows outside the box"):
        Benchmark(**{**good, "x0_box": [(-0.5, 0.2), (-0.2, 0.2)]})
    with pytest.raises(TypeError, match="Benchmark: cost must be a kncontrol.QuadraticCost; got str"):
        Benchmark(**{**good, "cost": "quadratic"})
    with pytest.raises(ValueError, match="Benchmark: name must be letters"):
        Benchmark(**{**good, "name": "my bench/1"})
    with pytest.raises(ValueError, match="Benchmark.orbits must be > 0"):
        Benchmark(**{**good, "orbits": 0})
    with pytest.raises(ValueError, match=r"strategies: unknown strategy key\(s\) \['warp'\] for benchmark 'cstr'"):
        compare("cstr", ["warp"], progress=False)


def test_registered_benchmarks_use_the_models_setups():
    """Each registered benchmark holds its plant module's family, cost and box."""
    from models import ball_beam, quadruple_tank

    assert list(BENCHMARKS) == ["cstr", "tank", "pendulum", "van_der_pol", "landau_stuart", "quadruple_tank",
                                "ball_beam", "maglev", "friction_drive", "cart_pole_friction"]
    qt = BENCHMARKS["quadruple_tank"]
    np.testing.assert_array_equal(qt.x0_box, quadruple_tank.X0_BOUNDS)
    np.testing.assert_array_equal(qt.families["lqr_box"].bounds, quadruple_tank.default_family().bounds)
    np.testing.assert_array_equal(qt.cost.Qf, quadruple_tank.default_cost().Qf)
    assert BENCHMARKS["ball_beam"].cost.horizon == ball_beam.HORIZON
    cstr = BENCHMARKS["cstr"]
    assert cstr.default_peers is False and cstr.paper["lqr"]["cost"] == 0.065
    from comparisons.engine.strategies import select

    assert [s.key for s in select(cstr)] == ["nmpc_do_mpc", "lqr", "koopman_mpc_radial", "koopman_mpc_linear_radial",
                                             "ol_synthesis_2", "ol_synthesis_3", "kn_synthesis_2", "kn_synthesis_3",
                                             "nmpc_casadi", "linear_mpc_osqp", "lqr_discrete"]
    assert {s.key for s in select(cstr, peers=True)} - {s.key for s in select(cstr)} == {
        "sindy_lqr", "sindy_nmpc", "sindy_tuned", "edmdc_lqr", "edmdc_mpc", "direct_tpe", "direct_cma"}
    assert all(s.peer for s in select(BENCHMARKS["tank"]) if s.key.startswith(("sindy", "edmdc", "direct")))
    # the CSTR's initial states are the job's: uniform in [-1/4, 1/4]^2 from default_rng(seed)
    np.testing.assert_array_equal(cstr.initial_states(12, 0),
                                  np.random.default_rng(0).uniform(-0.25, 0.25, (12, 2)))
