"""The comparison job: CLI smoke test, schema, determinism, failure handling, bad arguments."""
import json
import subprocess
import sys

import numpy as np
import pytest

from kncontrol.compare import KEYS, run_comparison

TINY = ["--orbits", "2", "--steps", "5", "--m", "120", "--candidates", "32", "--no-figures"]
FAST = "lqr,lqr_discrete,kn_synthesis_2,linear_mpc_osqp,nmpc_casadi"


def run_cli(*args, check=True):
    return subprocess.run([sys.executable, "-m", "kncontrol.cli", *args], capture_output=True, text=True,
                          check=check, timeout=900)


def test_cli_smoke_every_strategy_and_schema(tmp_path):
    out = tmp_path / "cmp"
    r = run_cli("compare", "cstr", "--out", str(out), *TINY[:-1])
    assert "| Strategy |" in r.stdout
    for f in ("table.md", "table.csv", "results.json", "run.log", "run_log.json", "orbits.png"):
        assert (out / f).exists(), f
    res = json.loads((out / "results.json").read_text())
    assert res["orbits"] == 2 and res["steps"] == 5 and res["seed"] == 0
    keys = [s["key"] for s in res["strategies"]]
    assert keys == KEYS
    for s in res["strategies"]:
        assert set(s) >= {"key", "name", "cost", "cost_vs_lqr", "time_per_step_s", "failures", "params", "paper"}
        assert s["error"] is None, (s["key"], s["error"])
        assert s["cost"] > 0 and s["time_per_step_s"] > 0
    rows = {s["key"]: s for s in res["strategies"]}
    assert rows["lqr"]["cost_vs_lqr"] == pytest.approx(1.0)
    assert rows["lqr"]["paper"]["cost"] == 0.065 and rows["nmpc_casadi"]["paper"] is None
    assert len(rows["kn_synthesis_3"]["params"]) == 3 and rows["nmpc_do_mpc"]["params"] is None
    # the orbit cost is sum_{t=0}^{steps} |x_t|^2 + a_t^2 from the same initial states for every row
    x0 = np.array(res["initial_states"])
    assert x0.shape == (2, 2) and np.all(np.abs(x0) <= 0.25)


def test_same_seed_same_results(tmp_path):
    a = run_comparison(orbits=2, steps=4, m=100, n_candidates=16, only=FAST.split(","), out=tmp_path / "a",
                       figures=False, verbose=False)
    b = run_comparison(orbits=2, steps=4, m=100, n_candidates=16, only=FAST.split(","), out=tmp_path / "b",
                       figures=False, verbose=False)
    ra = json.loads((tmp_path / "a" / "results.json").read_text())
    rb = json.loads((tmp_path / "b" / "results.json").read_text())
    for sa, sb in zip(ra["strategies"], rb["strategies"]):
        assert sa["key"] == sb["key"] and sa["cost"] == sb["cost"] and sa["params"] == sb["params"]
    c = run_comparison(orbits=2, steps=4, m=100, n_candidates=16, only=["lqr"], seed=1, figures=False, verbose=False)
    assert c.row("lqr")["cost"] != a.row("lqr")["cost"]


def test_injected_failing_strategy_is_reported_not_raised(tmp_path):
    calls = {"n": 0}

    def broken(x):
        calls["n"] += 1
        if calls["n"] % 2 == 0:
            raise RuntimeError("solver exploded")
        return np.array([0.0])

    res = run_comparison(orbits=2, steps=4, m=100, n_candidates=16, only=["lqr"], figures=False, verbose=False,
                         out=tmp_path, extra_strategies={"broken": ("Broken controller", broken)})
    row = res.row("broken")
    assert row["failures"] == 5 and row["cost"] > 0
    assert "solver exploded" in row["failure_messages"][0]
    assert "Broken controller" in (tmp_path / "table.md").read_text()


def test_cli_bad_arguments_give_usage_errors():
    r = run_cli("compare", "cstr", "--orbits", "0", check=False)
    assert r.returncode == 2 and "expected a positive integer, got 0" in r.stderr
    r = run_cli("compare", "tank", check=False)
    assert r.returncode == 2 and "invalid choice: 'tank'" in r.stderr
    r = run_cli("compare", "cstr", "--only", "lqr,warp_drive", "--orbits", "1", check=False)
    assert r.returncode == 2 and "unknown strategy key(s) ['warp_drive']" in r.stderr
    r = run_cli("compare", "cstr", "--sweep", "seeds=5", check=False)
    assert r.returncode == 2 and "--sweep must look like seeds=A:B" in r.stderr
    r = run_cli("frobnicate", check=False)
    assert r.returncode == 2
