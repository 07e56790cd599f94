"""The CSTR job through the benchmark engine: the pre-move table, schema, determinism, failures, bad arguments."""
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from comparisons import BENCHMARKS, compare
from comparisons.engine.strategies import select, strategy_set

CSTR = BENCHMARKS["cstr"]
KEYS = [s.key for s in strategy_set(CSTR) if not s.peer]          # every CSTR row but the peers'
DEFAULT_KEYS = [s.key for s in select(CSTR)]                       # the paper's 11 rows

TINY = ["--orbits", "2", "--steps", "5", "--m", "120", "--candidates", "32", "--no-figures"]
FAST = "lqr,lqr_discrete,kn_synthesis_2,linear_mpc_osqp,nmpc_casadi"
REFERENCE = Path(__file__).parent / "data" / "compare_cstr_small.json"
TIME_FIELDS = ("time_per_step_s", "max_time_per_step_s")


def run_cli(*args, check=True, env=None):
    return subprocess.run([sys.executable, "-m", "kncontrol.cli", *args], capture_output=True, text=True,
                          check=check, timeout=900, env=None if env is None else {**os.environ, **env})


# The reference was written under OpenBLAS's generic Prescott kernel, which every x86-64 CPU runs: the job
# under the same kernel is the same operations on any machine, so floats can be compared bit for bit
# (under the machine's own kernel, BLAS sums in another order and the last bits differ).
REFERENCE_BLAS = {"OPENBLAS_CORETYPE": "Prescott", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"),
                    reason="the reference is pinned to OpenBLAS's x86-64 Prescott kernel")
def test_cli_table_identical_to_the_pre_move_job_and_schema(tmp_path):
    """``kncontrol compare cstr`` at small size gives, apart from times, exactly the rows of the CSTR job
    before it became the engine (tests/data/compare_cstr_small.json, written by the pre-move code with
    these settings): every shared field equal, floats bit for bit."""
    out = tmp_path / "cmp"
    # --full-propagator: the Koopman MPC rows on the full propagator, as the pre-move job ran them (the default
    # reduced rows are checked against these in the next test)
    r = run_cli("compare", "cstr", "--out", str(out), "--cache", str(tmp_path / "cache"), *TINY[:-1], "--workers", "1",
                "--full-propagator", env=REFERENCE_BLAS)
    assert "| Strategy |" in r.stdout
    assert "Lifted recursion: the spectral radius of the propagator" in (out / "table.md").read_text()
    # 2 KN laws, 2 models, 2 open-loop laws, 2 family optima (the regret's reference)
    assert len(list((tmp_path / "cache").glob("*.pkl"))) == 8
    for f in ("table.md", "table.csv", "results.json", "run.log", "run_log.json", "orbits.png"):
        assert (out / f).exists(), f
    res = json.loads((out / "results.json").read_text())
    ref = json.loads(REFERENCE.read_text())
    assert [s["key"] for s in res["strategies"]] == [s["key"] for s in ref["strategies"]] == DEFAULT_KEYS
    for k in ("orbits", "steps", "seed", "m", "initial_states"):
        assert res[k] == ref[k], k
    for new, old in zip(res["strategies"], ref["strategies"]):
        for field, value in old.items():
            assert new[field] == value, (old["key"], field, new[field], value)
        assert new["error"] is None and new["skipped"] is False and new["reason"] is None
        assert new["time_per_step_s"] > 0
    rows = {s["key"]: s for s in res["strategies"]}
    assert rows["lqr"]["cost_vs_lqr"] == pytest.approx(1.0)
    assert rows["lqr"]["paper"]["cost"] == 0.065 and rows["nmpc_casadi"]["paper"] is None
    assert rows["kn_synthesis_2"]["data"] == "120 closed-loop snapshots" and rows["lqr"]["data"] == "true model"
    assert rows["koopman_mpc_radial"]["data"] == "120 open-loop snapshots"
    # cost relative to the cheapest row: 1 for the cheapest
    costs = np.array([s["cost"] for s in res["strategies"]])
    np.testing.assert_allclose([s["cost_vs_best"] for s in res["strategies"]], costs / costs.min(), rtol=1e-15)
    # regret: mean orbit cost over the family optimum minus one; its family is recorded
    assert rows["kn_synthesis_3"]["family"] == "3" and rows["nmpc_casadi"]["family"] == "2"
    x0 = np.array(res["initial_states"])
    assert x0.shape == (2, 2) and np.all(np.abs(x0) <= 0.25)


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"),
                    reason="the reference is pinned to OpenBLAS's x86-64 Prescott kernel")
def test_default_koopman_mpc_rows_within_half_a_percent_of_the_full_propagator_rows(tmp_path):
    """The default Koopman MPC rows run on the balanced truncation where the lifted recursion is stable:
    their costs are within 0.5% of the ``--full-propagator`` rows (which the test above shows are the
    pre-move job's, bit for bit); a row whose recursion is not stable keeps the full propagator."""
    keys = ["koopman_mpc_radial", "koopman_mpc_linear_radial"]
    args = [*TINY, "--m", "200", "--workers", "1", "--only", ",".join(keys)]   # m = 200: lin.-rad. radius 0.93
    rows = {}
    for flag in ((), ("--full-propagator",)):
        out = tmp_path / f"cmp{len(flag)}"
        run_cli("compare", "cstr", "--out", str(out), *args, *flag, env=REFERENCE_BLAS)
        rows[bool(flag)] = {s["key"]: s for s in json.loads((out / "results.json").read_text())["strategies"]}
    red, full = rows[False], rows[True]
    assert "reduced propagator: balanced truncation" in red["koopman_mpc_linear_radial"]["note"]
    assert full["koopman_mpc_linear_radial"]["note"] is None
    for k in keys:
        assert abs(red[k]["cost"] / full[k]["cost"] - 1.0) <= 5e-3, (k, red[k]["cost"], full[k]["cost"])
        if red[k]["note"] is None:                     # not reduced: the same row
            assert red[k]["cost"] == full[k]["cost"]


def test_same_seed_same_results(tmp_path):
    kw = dict(orbits=2, steps=4, m=100, n_candidates=16, strategies=FAST.split(","), figures=False, progress=False,
              regret=False)
    a = compare("cstr", out=tmp_path / "a", **kw)
    b = compare("cstr", out=tmp_path / "b", **kw)
    ra = json.loads((tmp_path / "a" / "results.json").read_text())
    rb = json.loads((tmp_path / "b" / "results.json").read_text())
    for sa, sb in zip(ra["strategies"], rb["strategies"]):
        assert sa["key"] == sb["key"] and sa["cost"] == sb["cost"] and sa["params"] == sb["params"]
    c = compare("cstr", **{**kw, "strategies": ["lqr"], "seed": 1})
    assert c.row("lqr").cost != a.row("lqr").cost


def test_injected_failing_strategy_is_reported_not_raised(tmp_path):
    calls = {"n": 0}

    def broken(x):
        calls["n"] += 1
        if calls["n"] % 2 == 0:
            raise RuntimeError("solver exploded")
        return np.array([0.0])

    res = compare("cstr", orbits=2, steps=4, m=100, n_candidates=16, strategies=["lqr"], figures=False, progress=False,
                  out=tmp_path, extra_strategies={"broken": ("Broken controller", broken)}, regret=False)
    row = res.row("broken")
    assert row.failures == 5 and row.cost > 0        # 10 calls, every second one raised
    assert "solver exploded" in row.failure_messages[0]
    assert "Broken controller" in (tmp_path / "table.md").read_text()


def test_cli_bad_arguments_give_usage_errors():
    r = run_cli("compare", "cstr", "--orbits", "0", check=False)
    assert r.returncode == 2 and "expected a positive integer, got 0" in r.stderr
    r = run_cli("compare", "cstrr", check=False)
    assert r.returncode == 2 and "unknown name 'cstrr'" in r.stderr and "did you mean 'cstr'" in r.stderr
    r = run_cli("compare", "cstr", "--only", "lqr,warp_drive", "--orbits", "1", check=False)
    assert r.returncode == 2 and "--only: unknown strategy key(s) ['warp_drive']" in r.stderr
    r = run_cli("compare", "cstr", "--strategies", " , ", check=False)
    assert r.returncode == 2 and "--strategies: expected a comma-separated list" in r.stderr
    r = run_cli("compare", "cstr", "--sweep", "seeds=5", check=False)
    assert r.returncode == 2 and "--sweep must look like seeds=A:B" in r.stderr
    r = run_cli("compare", "cstr", "--only", "lqr", "--extended", check=False)
    assert r.returncode == 2 and "--extended adds the extended (relift) rows" in r.stderr
    r = run_cli("frobnicate", check=False)
    assert r.returncode == 2


def test_dask_local_cluster_gives_the_local_table(tmp_path):
    """``--dask ADDRESS`` runs the same task graph on a dask.distributed cluster: same rows as in-process."""
    distributed = pytest.importorskip("distributed", reason="the optional dask extra is not installed")
    only = ["lqr", "kn_synthesis_2", "ol_synthesis_2", "koopman_mpc_linear_radial"]
    kw = dict(orbits=2, steps=4, m=100, n_candidates=16, strategies=only, figures=False, progress=False)
    local = compare("cstr", workers=1, **kw)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        with distributed.get_task_stream(client) as stream:
            remote = compare("cstr", dask=cluster.scheduler_address, out=tmp_path, **kw)
    ran = {t["key"].split("-")[0] for t in stream.data}       # the cluster ran the tasks, not this process
    assert {"_learn_task", "_worker"} <= ran, ran
    assert sum(1 for t in stream.data if t["key"].startswith("_worker")) == len(only)
    assert [r.key for r in remote.rows] == [k for k in KEYS if k in only]
    for a, b in zip(local.rows, remote.rows):
        assert b.error is None, (b.key, b.error)
        assert a.key == b.key and a.params == b.params and a.regret == b.regret
        assert a.orbit_costs == b.orbit_costs
    assert json.loads((tmp_path / "run_log.json").read_text())["settings"]["dask"] == cluster.scheduler_address


def test_failed_learning_task_fails_its_rows_only(monkeypatch):
    """A learning task that raises is recorded; the rows that need it are failed rows, the others run."""
    import comparisons.engine.scheduler as sched

    real = sched._learn_task

    def flaky(source, task, settings, deps):
        if task == "kn_synthesis_2":
            raise np.linalg.LinAlgError("Gram matrix not positive definite")
        return real(source, task, settings, deps)

    monkeypatch.setattr(sched, "_learn_task", flaky)
    res = compare("cstr", orbits=2, steps=4, m=100, n_candidates=16,
                  strategies=["lqr", "kn_synthesis_2", "kn_synthesis_3"], workers=1, figures=False, progress=False,
                  regret=False)
    assert res.row("kn_synthesis_2").cost is None and res.row("kn_synthesis_2").status == "failed"
    assert "learning kn_synthesis_2 failed: LinAlgError: Gram matrix" in res.row("kn_synthesis_2").error
    assert res.row("kn_synthesis_3").cost > 0 and res.row("lqr").cost > 0
    assert "FAILED" in res.to_markdown()


def test_cache_reuses_learned_artefacts_by_data_hash(tmp_path):
    """A second run with ``cache=`` reads every learned artefact back (same rows); another seed misses;
    a damaged entry is reported and recomputed."""
    only = ["kn_synthesis_2", "koopman_mpc_linear_radial"]
    kw = dict(orbits=2, steps=4, m=100, n_candidates=16, strategies=only, workers=1, figures=False, progress=False,
              cache=tmp_path / "cache", regret=False)
    first = compare("cstr", **kw)
    entries = sorted(p.name for p in (tmp_path / "cache").glob("*.pkl"))
    assert [e.split("-")[0] for e in entries] == ["kn_synthesis_2", "ol_linear_radial"]
    second = compare("cstr", out=tmp_path / "out", **kw)
    log = (tmp_path / "out" / "run.log").read_text()
    assert log.count("from the cache") == 2
    for a, b in zip(first.rows, second.rows):
        assert a.params == b.params and a.orbit_costs == b.orbit_costs
    compare("cstr", **{**kw, "seed": 1, "strategies": ["kn_synthesis_2"]})
    assert len(list((tmp_path / "cache").glob("kn_synthesis_2-*.pkl"))) == 2
    (tmp_path / "cache" / entries[0]).write_bytes(b"not a pickle")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        third = compare("cstr", **{**kw, "strategies": ["kn_synthesis_2"]})
    assert third.row("kn_synthesis_2").params == first.row("kn_synthesis_2").params


def _cstr_task_graph(keys) -> dict:
    """``("learn" | "run", key) -> dependencies`` of the CSTR strategies ``keys`` (regret tasks left out)."""
    from comparisons.engine.api import prepare_job
    from comparisons.engine.scheduler import task_graph

    job, _ = prepare_job("cstr", list(keys), regret=False)
    return {n[1:]: tuple(d[1:] for d in deps) for n, deps in task_graph([job]).items()}


def test_task_graph_dependencies():
    g = _cstr_task_graph(["ol_synthesis_2", "lqr"])
    assert g == {("learn", "ol_synthesis_2"): (("learn", "ol_linear_radial"),),
                 ("learn", "ol_linear_radial"): (),
                 ("run", "ol_synthesis_2"): (("learn", "ol_synthesis_2"),),
                 ("run", "lqr"): ()}
    full = _cstr_task_graph(KEYS)
    assert sum(1 for n in full if n[0] == "run") == len(KEYS)
    assert sorted(n[1] for n in full if n[0] == "learn") == sorted(
        ["ol_radial", "ol_linear_radial", "ol_synthesis_2", "ol_synthesis_3", "kn_synthesis_2", "kn_synthesis_3",
         "ol_synthesis_2_relift", "ol_synthesis_3_relift"])
    assert full[("learn", "ol_synthesis_3_relift")] == (("learn", "ol_linear_radial"),)
    assert full[("run", "koopman_mpc_radial_relift")] == (("learn", "ol_radial"),)


def test_longest_chains_start_first():
    """The scheduler starts the Koopman MPC chains (learn the model, then ~45 s of MPC) before the rest."""
    from comparisons.engine.api import prepare_job
    from comparisons.engine.scheduler import ranks, task_graph

    job, _ = prepare_job("cstr")
    graph = task_graph([job])
    order = [n[1:] for n in sorted(graph, key=ranks([job], graph).__getitem__)]
    assert order[:4] == [("learn", "ol_radial"), ("learn", "ol_linear_radial"), ("run", "koopman_mpc_radial"),
                         ("run", "koopman_mpc_linear_radial")]
    assert order.index(("learn", "ol_synthesis_2")) < order.index(("learn", "kn_synthesis_2"))


def test_cache_rejects_an_empty_folder_name():
    from comparisons.engine.cache import ArtefactCache

    with pytest.raises(ValueError, match="cache folder must be a path; got ''"):
        ArtefactCache("")


def test_extended_rows_relift_variants(tmp_path):
    """``extended=True`` adds the relift variants of the open-loop rows, on the same learned models."""
    res = compare("cstr", orbits=2, steps=4, m=100, n_candidates=16, workers=1, figures=False, progress=False,
                  strategies=["lqr", "ol_synthesis_2", "ol_synthesis_2_relift", "koopman_mpc_radial",
                              "koopman_mpc_radial_relift"], out=tmp_path, regret=False)
    for r in res.rows:
        assert r.error is None and r.cost > 0, (r.key, r.error)
    assert res.row("ol_synthesis_2_relift").params != res.row("ol_synthesis_2").params
    assert "Lifted vs relift (cost / LQR, same learned models): `koopman_mpc_radial`" in \
        (tmp_path / "table.md").read_text()
    assert set(KEYS) - set(DEFAULT_KEYS) == {"koopman_mpc_radial_relift", "koopman_mpc_linear_radial_relift",
                                             "ol_synthesis_2_relift", "ol_synthesis_3_relift"}


def test_sweep_aggregates_the_per_seed_tables(tmp_path):
    from comparisons.engine.sweep import sweep

    res = sweep([0, 1, 2], tmp_path, "cstr", orbits=2, steps=4, m=100, n_candidates=16,
                strategies=["lqr", "lqr_discrete"], workers=1, figures=False, progress=False, regret=False)
    ratios = [json.loads((tmp_path / f"seed-{s}" / "results.json").read_text())["strategies"][1]["cost_vs_lqr"]
              for s in (0, 1, 2)]
    d = {a["key"]: a for a in res["strategies"]}["lqr_discrete"]
    assert d["n"] == 3 and d["cost_vs_lqr_per_seed"] == ratios
    assert d["cost_vs_lqr_mean"] == pytest.approx(np.mean(ratios), rel=1e-14)
    assert d["cost_vs_lqr_geomean"] == pytest.approx(np.exp(np.mean(np.log(ratios))), rel=1e-14)
    lo, hi = d["cost_vs_lqr_geomean_ci95"]
    assert 0 < lo < d["cost_vs_lqr_geomean"] < hi
    assert json.loads((tmp_path / "sweep.json").read_text())["seeds"] == [0, 1, 2]
    assert "95% CI (log scale)" in (tmp_path / "sweep.md").read_text()


def test_failed_dependency_names_the_learning_task(monkeypatch):
    """ol_linear_radial fails: every row that needs it (directly, or through open-loop synthesis) is a failed
    row naming it; the others run."""
    import comparisons.engine.scheduler as sched

    real = sched._learn_task

    def flaky(source, task, settings, deps):
        if task == "ol_linear_radial":
            raise MemoryError("no room for the Gram matrix")
        return real(source, task, settings, deps)

    monkeypatch.setattr(sched, "_learn_task", flaky)
    res = compare("cstr", orbits=2, steps=4, m=100, n_candidates=16, workers=1, figures=False, progress=False,
                  strategies=["lqr", "ol_synthesis_2", "koopman_mpc_linear_radial", "koopman_mpc_radial"],
                  regret=False)
    for key in ("ol_synthesis_2", "koopman_mpc_linear_radial"):
        assert res.row(key).cost is None
        assert "learning ol_linear_radial failed: MemoryError: no room for the Gram matrix" in res.row(key).error
    assert res.row("koopman_mpc_radial").cost > 0 and res.row("lqr").cost > 0


def test_in_process_run_leaves_the_callers_blas_threads_alone():
    from threadpoolctl import threadpool_info

    before = [p["num_threads"] for p in threadpool_info()]
    compare("cstr", orbits=1, steps=2, strategies=["lqr"], workers=2, figures=False, progress=False, regret=False)
    assert [p["num_threads"] for p in threadpool_info()] == before


def test_bad_strategies_and_cache_arguments(tmp_path):
    with pytest.raises(ValueError, match="strategies: expected at least one strategy key"):
        compare("cstr", strategies=[], figures=False, progress=False)
    with pytest.raises(ValueError, match="extended=True adds the extended rows"):
        compare("cstr", strategies=["lqr"], extended=True, figures=False, progress=False)
    with pytest.raises(TypeError, match="strategies must be 'default' or a list of strategy keys, not a string"):
        compare("cstr", strategies="lqr", figures=False, progress=False)
    a_file = tmp_path / "not-a-folder"
    a_file.write_text("x")
    with pytest.raises(ValueError, match="cache: expected a writable folder; got '.*not-a-folder'"):
        compare("cstr", strategies=["lqr"], cache=a_file, figures=False, progress=False)


def test_cache_key_changes_with_settings_and_put_leaves_nothing_half_written(tmp_path):
    from comparisons.engine.cache import ArtefactCache

    c = ArtefactCache(tmp_path)
    k1 = c.key("kn_synthesis_2", "abc", {"m": 1000, "n_candidates": 512})
    assert k1 != c.key("kn_synthesis_2", "abc", {"m": 1000, "n_candidates": 256})
    assert k1 != c.key("kn_synthesis_2", "abd", {"m": 1000, "n_candidates": 512})
    assert k1 == c.key("kn_synthesis_2", "abc", {"n_candidates": 512, "m": 1000})
    with pytest.raises(Exception):
        c.put(k1, lambda: None)                  # not picklable
    assert list(tmp_path.iterdir()) == []


def test_pool_tasks_run_every_blas_library_single_threaded():
    """In a fresh worker, the one-thread limit must cover scipy's BLAS too (it is loaded by the task itself):
    otherwise the fits run on two threads, oversubscribe the cores and round differently."""
    code = ("from comparisons.engine.scheduler import blas_limit, Settings\n"
            "from threadpoolctl import threadpool_info\n"
            "with blas_limit(Settings(workers=2)):\n"
            "    import scipy.linalg\n"
            "    print(sorted({p['num_threads'] for p in threadpool_info() if p['user_api'] == 'blas'}))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                       env={**__import__("os").environ, "OPENBLAS_NUM_THREADS": "2"})
    assert r.stdout.strip() == "[1]", r.stdout


def test_small_table_orders_and_ratios_against_independent_references():
    """A small CSTR table: the discrete LQR row against a hand simulation with python-control's gain,
    and the ratios the physics fixes. With the true model, horizon 25 and the LQR terminal cost, the
    NMPCs and linear MPC track the discrete LQR to 0.5%; the KN law to 1%."""
    import control

    from models import cstr

    keys = ["lqr", "lqr_discrete", "nmpc_casadi", "linear_mpc_osqp", "kn_synthesis_2"]
    res = compare("cstr", orbits=3, steps=30, m=400, n_candidates=64, strategies=keys, figures=False, progress=False)
    p = cstr.plant()
    lin = p.linearize()
    K, _, _ = control.dlqr(np.asarray(lin.A), np.asarray(lin.B), np.eye(2), np.eye(1))
    x0 = CSTR.initial_states(3, 0)
    row = res.row("lqr_discrete")
    hand = []
    for x in x0:
        c = 0.0
        for _ in range(30):
            a = p.clip_actions(-(np.asarray(K) @ x))
            c += x @ x + a @ a
            x = p.step(x, a)
        a = p.clip_actions(-(np.asarray(K) @ x))
        hand.append(c + x @ x + a @ a)                      # the table sums t = 0..steps
    np.testing.assert_allclose(row.orbit_costs, hand, rtol=1e-6)
    ref = row.cost
    for k in ("nmpc_casadi", "linear_mpc_osqp"):
        assert abs(res.row(k).cost / ref - 1) < 5e-3, (k, res.row(k).cost, ref)
    assert abs(res.row("kn_synthesis_2").cost / ref - 1) < 1e-2
    assert res.row("lqr").cost >= ref * (1 - 5e-3)          # the continuous gain is not better than the discrete one
    # the regret's yardstick is the family optimum on the same 3 states and 31-stage cost: no law of the family
    # beats it (to its optimiser's tolerance), and the KN law is within 1% of it
    for k in ("lqr", "lqr_discrete", "kn_synthesis_2"):
        assert res.row(k).regret > -1e-6, (k, res.row(k).regret)
    assert res.row("kn_synthesis_2").regret < 1e-2
    best = res.artefacts["best_2"]
    assert res.row("lqr_discrete").regret == pytest.approx(np.mean(hand) / best["cost"] - 1, rel=1e-5)
