"""``kncontrol suite --robustness`` and ``--seeds`` (the suite over seeds as one task graph, on dask).

The robustness columns of the suite are checked against :func:`kncontrol.robustness` called by hand on a
controller built by hand, and against ``compare --robustness`` of the same row; the sweep over seeds on a
two-worker ``LocalCluster`` against one ``compare`` per seed in this process.
"""
import csv
import dataclasses
import io
import json
import subprocess
import sys

import numpy as np
import pytest

from comparisons import BENCHMARKS, compare
from comparisons.engine.suite import ROBUSTNESS_FIELDS, SUITE_FIELDS, run_suite, sweep_suite

KEYS = ["lqr_discrete", "linear_mpc_osqp"]
TINY = dict(orbits=2, steps=5, m=100, n_candidates=16, regret=False)
ROBUST = dict(perturb=0.2, robustness_plants=4)


@pytest.fixture(scope="module")
def robust_suite(tmp_path_factory):
    out = tmp_path_factory.mktemp("suite_robust")
    tank = BENCHMARKS["tank"]
    no_factory = dataclasses.replace(tank, name="tank_no_factory", plant_factory=None, nominal_params=None)
    res = run_suite([tank, no_factory], out=out, workers=1, strategies=KEYS, progress=False, figures=False,
                    robustness=True, **ROBUST, **TINY)
    return res, out


def test_suite_robustness_columns_are_kncontrol_robustness_of_each_row(robust_suite):
    """The suite's lqr_discrete row on the tank: ``kncontrol.robustness`` of the discrete LQR gain built here,
    on the benchmark's factory, initial states, orbit cost and sizes; every row as ``compare --robustness``."""
    from kncontrol.control import lqr
    from kncontrol.control.robust import robustness

    res, _ = robust_suite
    tank = BENCHMARKS["tank"]
    row = res.results[0].row("lqr_discrete")
    X0 = tank.initial_states(TINY["orbits"], tank.seed)
    ctrl = lqr(tank.plant, tank.cost.Q, tank.cost.R, kind="discrete")
    ref = robustness(ctrl, tank.plant_factory, tank.nominal_params, tank.orbit_cost, X0, perturb=ROBUST["perturb"],
                     n=ROBUST["robustness_plants"], seed=tank.seed, steps=TINY["steps"])
    assert row.cost_p90_perturbed == ref.cost_p90
    assert row.unstable_share == ref.unstable_share
    assert row.disk_margin["gain_min"] == ref.disk_margin.gain_min
    assert row.disk_margin["phase_margin_deg"] == ref.disk_margin.phase_margin_deg
    one = compare("tank", KEYS, workers=1, progress=False, figures=False, robustness=True, **ROBUST, **TINY)
    for key in KEYS:                                  # all but the wall time of the robustness run
        got, want = ({k: v for k, v in r.row(key).robustness.items() if k != "seconds"} for r in (res.results[0], one))
        assert got == want, key
    assert res.results[0].row("linear_mpc_osqp").disk_margin is None       # an MPC: no disk margin, noted
    assert one.row("linear_mpc_osqp").robustness["margin_note"]


def test_suite_robustness_files_and_the_benchmark_without_a_factory(robust_suite):
    res, out = robust_suite
    assert [r.benchmark.name for r in res.results] == ["tank", "tank_no_factory"]
    assert res.results[1].settings.robustness is False
    assert all(r.robustness is None for r in res.results[1].rows)
    # the rows without robustness have the same nominal costs as those with it (same seed, same states)
    assert [r.cost for r in res.results[1].rows] == [r.cost for r in res.results[0].rows]
    data = json.loads((out / "suite.json").read_text())
    for b in data["benchmarks"]:
        assert [list(r) for r in b["rows"]] == [list(SUITE_FIELDS + ROBUSTNESS_FIELDS)] * len(b["rows"])
    tank = {r["strategy"]: r for r in data["benchmarks"][0]["rows"]}
    assert tank["lqr_discrete"]["cost_p90_perturbed"] == res.results[0].row("lqr_discrete").cost_p90_perturbed
    assert all(r["cost_p90_perturbed"] is None for r in data["benchmarks"][1]["rows"])
    rows = list(csv.DictReader(io.StringIO((out / "suite.csv").read_text())))
    dm = res.results[0].row("lqr_discrete").disk_margin
    lq = next(r for r in rows if r["benchmark"] == "tank" and r["strategy"] == "lqr_discrete")
    assert [float(v) for v in lq["disk_margin"].split()[::2]] == pytest.approx(
        [dm["gain_min"], dm["phase_margin_deg"]], rel=1e-5)            # csv: 6 significant digits
    md = (out / "suite.md").read_text()
    assert "without a plant_factory, so without these columns: tank_no_factory" in md
    assert "Unstable: the share of perturbed plants" in md and "Disk margin of the nominal loop" in md


def test_suite_over_seeds_on_a_local_cluster_is_one_compare_per_seed(tmp_path):
    """``sweep_suite`` on a 2-worker LocalCluster: each seed's rows equal ``compare`` of that seed in this
    process, to the bit; the aggregate is over those rows; rows and tasks are counted from the graph."""
    distributed = pytest.importorskip("distributed")
    seeds = range(2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster, distributed.Client(cluster) as client:
        with distributed.get_task_stream(client) as stream:
            sw = sweep_suite(seeds, ["tank"], out=tmp_path, dask=cluster.scheduler_address, strategies=KEYS,
                             progress=False, **TINY)
    assert sum(1 for t in stream.data if t["key"].startswith("_worker")) == 4     # the cluster ran the rows
    assert (sw.rows, sw.tasks) == (4, 4)                # 1 benchmark x 2 seeds x 2 rows; no learning task
    assert sw.rows_per_second == 4 / sw.seconds["graph"]
    ratios = []
    for s in seeds:
        ref = compare("tank", KEYS, seed=s, workers=1, progress=False, figures=False, **TINY)
        got = sw.results["tank"][s]
        assert [r.key for r in got.rows] == KEYS
        for key in KEYS:
            assert got.row(key).cost == ref.row(key).cost and got.row(key).orbit_costs == ref.row(key).orbit_costs
        ratios.append(ref.row("linear_mpc_osqp").cost / ref.row("lqr_discrete").cost)
    agg = {a["key"]: a for a in sw.aggregates["tank"]}
    assert agg["linear_mpc_osqp"]["cost_vs_lqr_per_seed"] == pytest.approx(ratios, rel=1e-15)
    assert agg["linear_mpc_osqp"]["cost_vs_lqr_mean"] == pytest.approx(np.mean(ratios), rel=1e-15)
    data = json.loads((tmp_path / "suite_sweep.json").read_text())
    assert data["rows"] == 4 and data["seeds"] == [0, 1] and data["rows_per_second"] == sw.rows_per_second
    assert (tmp_path / "tank" / "seed-1" / "table.md").is_file() and (tmp_path / "tank" / "sweep.md").is_file()
    assert "rows/s" in (tmp_path / "suite_sweep.md").read_text()


@pytest.mark.parametrize("args, message", [
    (["--perturb", "0.2"], "--perturb sets the robustness columns: add --robustness"),
    (["--seeds", "3:1"], "--seeds must look like A:B with 0 <= A < B"),
    (["--seeds", "0:2", "--robustness"], "run --robustness without --seeds"),
])
def test_suite_cli_rejects_bad_robustness_and_seed_options(tmp_path, args, message):
    run = subprocess.run([sys.executable, "-m", "kncontrol.cli", "suite", "--out", str(tmp_path / "o"), *args],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and message in run.stderr, run.stderr[-2000:]
