"""``kncontrol suite``: two benchmarks at tiny size, in process and on a dask LocalCluster; its files; bad arguments."""
import csv
import io
import json

import numpy as np
import pytest

from comparisons.engine.suite import SUITE_FIELDS, run_suite

KEYS = ["lqr", "lqr_discrete", "linear_mpc_osqp", "kn_synthesis_tanh", "kn_synthesis_linear"]
TINY = dict(orbits=2, steps=4, m=100, n_candidates=16, strategies=KEYS, progress=False)


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    out = tmp_path_factory.mktemp("suite")
    return run_suite(["tank", "van_der_pol"], out=out, workers=1, **TINY), out


def test_suite_files_and_their_shape(suite):
    res, out = suite
    data = json.loads((out / "suite.json").read_text())
    assert list(data) == ["benchmarks"] and [b["name"] for b in data["benchmarks"]] == ["tank", "van_der_pol"]
    for b in data["benchmarks"]:
        assert [list(r) for r in b["rows"]] == [list(SUITE_FIELDS)] * len(b["rows"])
        own = json.loads((out / b["name"] / "results.json").read_text())["strategies"]
        assert [r["strategy"] for r in b["rows"]] == [s["key"] for s in own]
        for r, s in zip(b["rows"], own):          # the summary is the benchmark's own table
            assert (r["cost"], r["regret"], r["time_per_step_s"]) == (s["cost"], s["regret"], s["time_per_step_s"])
        costs = [r["cost"] for r in b["rows"] if r["status"] in ("ok", "warn")]   # a warn row has a cost
        np.testing.assert_allclose([r["cost_vs_best"] for r in b["rows"] if r["status"] in ("ok", "warn")],
                                   np.array(costs) / min(costs), rtol=1e-15)
        for f in ("table.md", "table.csv", "orbits.png", "run.log"):
            assert (out / b["name"] / f).is_file(), (b["name"], f)
    tank = {r["strategy"]: r for r in data["benchmarks"][0]["rows"]}
    assert set(tank) == {"lqr", "lqr_discrete", "linear_mpc_osqp", "kn_synthesis_tanh"}
    assert tank["lqr"]["status"] == "skipped" and "discrete-time" in tank["lqr"]["reason"]
    assert tank["lqr"]["cost"] is None
    # the suite's small KN run (few snapshots) misses the tank family's optimum by more than 5% on the true
    # plant: its row is warn, with the regret as the reason (comparisons.engine.api.REGRET_WARN)
    kn = tank["kn_synthesis_tanh"]
    assert kn["regret"] > 0.05 and kn["status"] == "warn" and f"is {kn['regret']:.1%}, over 5%" in kn["reason"]
    rows = list(csv.DictReader(io.StringIO((out / "suite.csv").read_text())))
    assert len(rows) == sum(len(b["rows"]) for b in data["benchmarks"])
    assert list(rows[0]) == ["benchmark", *SUITE_FIELDS]
    md = (out / "suite.md").read_text()
    assert "| strategy | tank | van_der_pol |" in md and "| `lqr` | skipped |" in md and "| `kn_synthesis` |" in md
    assert (out / "suite.png").stat().st_size > 10_000


def test_suite_on_a_dask_local_cluster_gives_the_local_rows(suite, tmp_path):
    distributed = pytest.importorskip("distributed", reason="the optional dask extra is not installed")
    local, _ = suite
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        with distributed.get_task_stream(client) as stream:
            remote = run_suite(["tank", "van_der_pol"], out=tmp_path, dask=cluster.scheduler_address, figures=False,
                               **TINY)
    ran = [t["key"].split("-")[0] for t in stream.data]
    n_rows = sum(r.status != "skipped" for res in local.results for r in res.rows)
    assert ran.count("_worker") == n_rows and "_learn_task" in ran      # both benchmarks' tasks on the cluster
    assert remote.to_dict() != {} and remote.results[0].benchmark.name == "tank"
    for a, b in zip(local.results, remote.results):
        for ra, rb in zip(a.rows, b.rows):
            assert (ra.key, ra.status, ra.params, ra.regret, ra.orbit_costs) == \
                   (rb.key, rb.status, rb.params, rb.regret, rb.orbit_costs)


def test_suite_cli_rejects_bad_benchmark_lists(tmp_path):
    from kncontrol.cli import main

    for argv, text in ((["--benchmarks", "tank,nosuch"], "--benchmarks: benchmark: unknown name 'nosuch'"),
                       (["--benchmarks", " , "], "--benchmarks: expected a comma-separated list"),
                       (["--dask", " "], "--dask: expected a scheduler address")):
        err = io.StringIO()
        with pytest.raises(SystemExit) as exc:
            from contextlib import redirect_stderr

            with redirect_stderr(err):
                main(["suite", "--out", str(tmp_path), *argv])
        assert exc.value.code == 2 and text in err.getvalue(), err.getvalue()
    with pytest.raises(ValueError, match="benchmarks: names must be unique"):
        run_suite(["tank", "tank"], **TINY)
