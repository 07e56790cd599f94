"""Rows whose learning or build raised a TrustWarning have status ``warn`` (table, results.json, CSV, suite),
the warnings raised in worker processes come back with the task's result, and the progress lines print the
table's (weighted) cost."""
import csv
import io
import json
import os
import re

import numpy as np
import pytest

from kncontrol import QuadraticCost
from comparisons import Benchmark, compare
from comparisons.engine.targets import load_target
from comparisons.engine.strategies import default_strategies
from comparisons.engine.tasks import geomean, orbit_costs
from models import tank

# A tank benchmark with three rows: the discrete LQR and the default KN synthesis (no TrustWarning at
# m = 60), a KN synthesis whose snapshots cover only half the family's box (kncontrol.synthesize cuts the
# search box to the data and raises a TrustWarning saying so: a structural warning, not a numerical one),
# and a row whose own build raises a TrustWarning (a refinement inside a row). The task records the
# process it ran in, to show the warning came back from a worker.
USER_FILE = '''
import os
import warnings
from functools import partial

from kncontrol import QuadraticCost, TrustWarning
from comparisons import Benchmark, Strategy
from comparisons.engine.strategies import build_explicit, default_strategies
from comparisons.engine.tasks import LearnTask
from models import tank


def learn_half_box(bench, settings, deps, cached):
    from kncontrol import KoopmanNemytskii, synthesize
    from kncontrol.data.snapshots import sample_snapshots

    fam = bench.families["tanh"]
    data = sample_snapshots(bench.plant, fam, settings.m, seed=settings.seed, v_bounds=[(-1.0, 0.0)])

    def compute():
        model = KoopmanNemytskii().fit(data, family=fam)
        res = synthesize(model, fam, bench.cost, bench.synthesis_states(settings.seed), n_candidates=16)
        return {"params": res.params, "data_hash": model.data_hash_}

    out, hit = cached(data.data_hash(), compute)
    return out, {"pid": os.getpid()}, hit


def build_warning(art, bench, settings):
    warnings.warn("refine: round 2 did not reduce the predicted cost", TrustWarning)
    return build_explicit(art, bench, settings, task="kn_synthesis_tanh", family="tanh")


def tank_bench():
    fam = tank.policy_family()
    cost = QuadraticCost.create(1, 1, Q=1.0, R=1.0, horizon=10)
    b = Benchmark(tank.plant(), cost, {"tanh": fam}, [(-1.0, 1.0)], orbits=2, steps=5, m=60, name="tank_warn")
    rows = {s.key: s for s in default_strategies(b)}
    half = LearnTask("kn_half_box", learn_half_box, weight=5.0)
    strategies = (
        rows["lqr_discrete"], rows["kn_synthesis_tanh"],
        Strategy("kn_half_box", "KN synthesis, data on half the box",
                 partial(build_explicit, task="kn_half_box", family="tanh"), needs=(half,), family="tanh"),
        Strategy("refined", "KN law, refined in the row", build_warning, needs=rows["kn_synthesis_tanh"].needs,
                 family="tanh"))
    object.__setattr__(b, "strategies", strategies)
    return b
'''
CUT = "the family's box was cut to the data's policy box"
REFINE = "refine: round 2 did not reduce the predicted cost"


@pytest.fixture(scope="module")
def warn_run(tmp_path_factory):
    """The benchmark on a pool of 2 spawned workers (a file target: the workers rebuild it), with a cache."""
    root = tmp_path_factory.mktemp("warn")
    path = root / "warn_bench.py"
    path.write_text(USER_FILE)
    bench = load_target(f"{path}:tank_bench")
    out = root / "out"
    res = compare(bench, workers=2, progress=False, out=out, figures=False, cache=root / "cache")
    return res, out, bench, root


def test_a_trust_warning_in_a_worker_makes_a_warn_row(warn_run):
    res, out, _, _ = warn_run
    # learned in a worker process: the warning came back with the task's result, not on its stderr
    assert res.info["kn_half_box"]["pid"] != os.getpid()
    assert any(CUT in w for w in res.warnings["kn_half_box"])
    row = res.row("kn_half_box")
    assert row.status == "warn" and row.error is None and not row.skipped and row.cost > 0
    assert len(row.warnings) == 1 and CUT in row.warnings[0]
    # a TrustWarning of the row's own build (run in a worker too)
    ref = res.row("refined")
    assert ref.status == "warn" and ref.warnings == [REFINE] and ref.cost > 0
    # the table: the cost cell says warn, the reasons are listed under it
    md = (out / "table.md").read_text()
    assert re.search(r"\| `kn_half_box` \| [0-9.]+ \(warn: synthesize: the family's box was cut", md)
    assert "Rows with a TrustWarning" in md and f"- `refined` warn: {REFINE}" in md
    assert f"- `kn_half_box` warn: {row.warnings[0]}" in md
    # results.json: status and the warnings, the cost unchanged; the skip reason stays empty
    data = {s["key"]: s for s in json.loads((out / "results.json").read_text())["strategies"]}
    assert data["kn_half_box"]["status"] == "warn" and data["kn_half_box"]["warnings"] == row.warnings
    assert data["kn_half_box"]["cost"] == row.cost and data["kn_half_box"]["reason"] is None
    assert data["refined"]["status"] == "warn" and data["refined"]["warnings"] == [REFINE]
    rows = {r["key"]: r for r in csv.DictReader(io.StringIO((out / "table.csv").read_text()))}
    assert rows["kn_half_box"]["status"] == "warn" and CUT in rows["kn_half_box"]["warnings"]
    # the progress line and run.log say so; run_log.json keeps the task's warnings
    log = (out / "run.log").read_text()
    assert re.search(r"kn_half_box: cost [0-9.]+, .*; warn \(TrustWarning\): synthesize: the family's box", log)
    assert json.loads((out / "run_log.json").read_text())["learning_warnings"]["kn_half_box"] == row.warnings
    assert "(2 ok, 2 warn, 0 skipped, 0 failed)" in res.summary()


def test_rows_without_a_warning_stay_ok(warn_run):
    res, out, _, _ = warn_run
    data = {s["key"]: s for s in json.loads((out / "results.json").read_text())["strategies"]}
    for key in ("lqr_discrete", "kn_synthesis_tanh"):
        row = res.row(key)
        assert row.status == "ok" and row.warnings == [] and row.cost > 0, (key, row.warnings)
        assert data[key]["status"] == "ok" and data[key]["warnings"] == []
        assert f"| `{key}` | {row.cost:.4f} | " in (out / "table.md").read_text()
    assert "kn_synthesis_tanh" not in res.warnings


def test_a_cached_artefact_keeps_its_warnings_and_the_suite_shows_warn_rows(warn_run, tmp_path):
    from comparisons.engine.suite import SuiteResult, cell_label

    first, _, bench, root = warn_run
    again = compare(bench, workers=1, progress=False, cache=root / "cache")       # in this process, cache hits
    for key in ("kn_half_box", "kn_synthesis_tanh"):
        assert any(f"learned {key}: " in ln and "from the cache" in ln for ln in again.log), again.log
    for key in ("kn_half_box", "lqr_discrete", "kn_synthesis_tanh", "refined"):
        a, b = first.row(key), again.row(key)
        assert (a.status, a.warnings, a.params) == (b.status, b.warnings, b.params), key
    suite = SuiteResult((first,), {})
    md = suite.to_markdown()
    assert re.search(r"\| `kn_half_box` \| [0-9.]+ warn \|", md) and re.search(r"\| `lqr_discrete` \| [0-9.]+ \|", md)
    assert "`warn`: it ran, but a TrustWarning" in md and f"- tank_warn / `refined`: {REFINE}" in md
    suite_rows = {r["strategy"]: r for r in suite.to_dict()["benchmarks"][0]["rows"]}
    assert suite_rows["kn_half_box"]["status"] == "warn" and CUT in suite_rows["kn_half_box"]["reason"]
    assert suite_rows["kn_synthesis_tanh"]["status"] == "ok" and suite_rows["kn_synthesis_tanh"]["reason"] is None
    assert cell_label(first.row("kn_half_box")).endswith("\nwarn") and "warn" not in cell_label(first.row("lqr_discrete"))
    suite.save(tmp_path, figures=True)                                  # the heat map draws the warn cells
    assert (tmp_path / "suite.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "suite.json").read_text())["benchmarks"][0]["rows"][2]["status"] == "warn"


def test_progress_lines_print_the_tables_weighted_cost(tmp_path):
    """With Q = 25 and R = 0.2 the progress line and run.log print the table's cost, not the identity sum."""
    fam = tank.policy_family()
    b = Benchmark(tank.plant(), QuadraticCost.create(1, 1, Q=1.0, R=1.0, horizon=10), {"tanh": fam}, [(-1.0, 1.0)],
                  table_cost=QuadraticCost.create(1, 1, Q=25.0, R=0.2, horizon=10), orbits=2, steps=5, m=60)
    keys = ["lqr_discrete", "linear_mpc_osqp"]
    assert {s.key for s in default_strategies(b)} >= set(keys)
    res = compare(b, keys, workers=1, progress=False, out=tmp_path, figures=False, regret=False)
    log = (tmp_path / "run.log").read_text()
    for key in keys:
        row, sim = res.row(key), res.orbits[key]
        x, a = sim["states"], sim["actions"]
        hand = np.einsum("oti->o", 25.0 * x * x) + np.einsum("oti->o", 0.2 * a * a)
        np.testing.assert_allclose(row.orbit_costs, hand, rtol=1e-12)
        printed = re.search(rf"\] {key}: cost ([0-9.]+),", log)
        assert printed, log
        assert printed.group(1) == f"{row.cost:.4f}", (printed.group(1), row.cost)
        assert f"{geomean(orbit_costs(sim)):.4f}" != printed.group(1)         # the unweighted sum differs


def _corner_law(art, bench, settings):
    """A "synthesised" law at the family's upper corner, far from the tank's optimum (about -0.5)."""
    fam = bench.families["tanh"]
    return fam.fixed(fam.bounds[:, 1], name="corner")


def test_a_synthesis_row_with_large_regret_is_warn_without_a_trust_warning(tmp_path):
    from comparisons import Strategy

    fam = tank.policy_family()
    cost = QuadraticCost.create(1, 1, Q=1.0, R=1.0, horizon=10)
    b = Benchmark(tank.plant(), cost, {"tanh": fam}, [(-1.0, 1.0)], orbits=2, steps=5, m=60, name="tank_regret")
    rows = {s.key: s for s in default_strategies(b)}
    object.__setattr__(b, "strategies", (rows["lqr_discrete"], Strategy(
        "corner_synthesis", "a law at the box's corner", _corner_law, family="tanh")))
    res = compare(b, workers=1, progress=False, out=tmp_path, figures=False)
    row = res.row("corner_synthesis")
    from comparisons.engine.api import REGRET_WARN

    assert row.regret is not None and row.regret > REGRET_WARN       # on the true plant
    assert row.status == "warn" and len(row.warnings) == 1
    assert f"is {row.regret:.1%}, over 5%" in row.warnings[0]
    assert res.row("lqr_discrete").status == "ok"                   # not a synthesis row
    data = {s["key"]: s for s in json.loads((tmp_path / "results.json").read_text())["strategies"]}
    assert data["corner_synthesis"]["status"] == "warn"
