"""The frictions a first benchmark file met (issue 24): a file that imports a module beside it, the
generated CLI reference, the regularisation option of the input-state rows, the final "wrote" line."""
import sys

import pytest

from comparisons import compare
from comparisons.engine.targets import load_target

SIBLING = '''
from kncontrol import QuadraticCost
from models import tank

X0_BOX = [(-1.0, 1.0)]


def cost():
    return QuadraticCost.create(1, 1, Q=1.0, R=1.0, horizon=10)
'''

USER_FILE = '''
from comparisons import Benchmark
from models import tank

import tank_parts                      # the module beside this file (no PYTHONPATH)


def bench():
    import tank_parts_lazy             # imported when the function runs
    return Benchmark(tank.plant(), tank_parts.cost(), {"tanh": tank.policy_family()}, tank_parts.X0_BOX,
                     orbits=2, steps=3, m=40, name="tank_sibling", description=tank_parts_lazy.TEXT)
'''


@pytest.fixture
def sibling_file(tmp_path):
    folder = tmp_path / "my_bench"
    folder.mkdir()
    (folder / "tank_parts.py").write_text(SIBLING)
    (folder / "tank_parts_lazy.py").write_text("TEXT = 'from the lazy sibling'\n")
    (folder / "tank_bench.py").write_text(USER_FILE)
    yield folder / "tank_bench.py"
    for name in ("tank_parts", "tank_parts_lazy"):
        sys.modules.pop(name, None)


def test_a_benchmark_file_imports_a_module_beside_it(sibling_file, monkeypatch):
    monkeypatch.chdir(sibling_file.parent.parent)          # not the file's folder: as `kncontrol compare my_bench/...`
    before = list(sys.path)
    bench = load_target("my_bench/tank_bench.py:bench")
    assert sys.path == before                               # for that load only
    assert str(sibling_file.parent) not in sys.path
    assert bench.name == "tank_sibling" and bench.description == "from the lazy sibling"
    assert bench.cost.horizon == 10 and bench.x0_box.tolist() == [[-1.0, 1.0]]


def test_worker_processes_load_the_file_with_its_sibling(sibling_file):
    bench = load_target(f"{sibling_file}:bench")
    res = compare(bench, ["lqr_discrete", "linear_mpc_osqp"], workers=2, progress=False, figures=False,
                  regret=False)
    assert [r.status for r in res.rows] == ["ok", "ok"], [r.summary() for r in res.rows]
    assert res.row("lqr_discrete").cost > 0


# ------------------------------------------------------------------ the ill-conditioned Gram warning
@pytest.fixture(scope="module")
def tank_open_loop():
    from kncontrol.data.snapshots import sample_open_loop
    from models import tank

    return sample_open_loop(tank.plant(), 300, method="uniform", seed=7)


def test_the_ill_conditioned_gram_warning_names_the_option_that_acts_on_it(tank_open_loop):
    import warnings

    from kncontrol.kernels import RadialKernel
    from kncontrol.learning.input_state import InputStateKoopman
    from comparisons.engine.tasks import fit_input_state

    # beta = 1e-13 on 300 tank snapshots: the Gram matrix's condition number is over 1e12 (the fit warns)
    with pytest.warns(RuntimeWarning, match=r"^ol_radial: InputStateKoopman: the regularised Gram matrix is "
                                            r"ill-conditioned .*this fit used beta = 1e-13\): pass a larger "
                                            r"regularization=BETA to InputStateKoopman, or run kncontrol compare "
                                            r"with --regularization BETA"):
        fit_input_state(InputStateKoopman(state_kernel=RadialKernel(k=2), regularization=1e-13), tank_open_loop,
                        "ol_radial")
    # the larger ridge the message suggests: no warning at all
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        model = fit_input_state(InputStateKoopman(state_kernel=RadialKernel(k=2), regularization=1e-8),
                                tank_open_loop, "ol_radial")
    assert model.regularization_ == 1e-8


def test_compare_passes_the_regularization_to_the_input_state_task(tank_open_loop):
    from comparisons.engine.registry import BENCHMARKS
    from comparisons.engine.scheduler import Settings
    from comparisons.engine.tasks import learn_input_state

    bench = BENCHMARKS["tank"]
    fresh = lambda data_hash, compute, context="": (compute(), False)        # noqa: E731 - no cache
    model, _, _ = learn_input_state(bench, Settings(m=300, seed=0, regularization=1e-8), {}, fresh, kernel="radial")
    assert model.regularization_ == 1e-8
    assert model.data_hash_ == tank_open_loop.data_hash()                 # the same snapshots (seed + 7)


@pytest.mark.parametrize("bad", [0.0, -1e-8, float("nan"), float("inf"), "1e-8", True])
def test_a_bad_regularization_is_refused_before_any_work(bad):
    with pytest.raises(ValueError, match=r"regularization: expected 'auto' or a positive finite ridge beta"):
        compare("tank", ["lqr_discrete"], regularization=bad, progress=False, figures=False)


@pytest.mark.parametrize("text", ["0", "-1e-8", "nan", "inf", "small"])
def test_the_cli_refuses_a_bad_regularization(text, capsys):
    from kncontrol.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["compare", "tank", f"--regularization={text}"])
    assert exc.value.code == 2
    assert "--regularization: expected 'auto' or a positive" in capsys.readouterr().err


# ------------------------------------------------------------------ the robustness columns
ROBUST_ARGS = ["--strategies", "lqr,linear_mpc_osqp", "--orbits", "2", "--steps", "12", "--m", "50",
               "--workers", "1", "--no-figures"]


def test_cli_robustness_columns_against_kncontrol_robustness(tmp_path, capsys):
    import json

    import numpy as np

    from kncontrol import robustness
    from kncontrol.cli import main
    from kncontrol.control import lqr
    from comparisons.engine.registry import BENCHMARKS

    out = tmp_path / "rb"
    assert main(["compare", "landau_stuart", "--out", str(out), "--robustness", "--perturb", "0.3",
                 "--robustness-plants", "5", *ROBUST_ARGS]) == 0
    printed = capsys.readouterr().out
    assert "run.log, run_log.json (" in printed                     # the final line names every file
    md = (out / "table.md").read_text()
    assert "| cost p90 (perturbed) | unstable | disk margin (gain, phase) |" in md
    assert "- `linear_mpc_osqp`: no disk margin: disk margins apply to explicit laws" in md
    rows = {r["key"]: r for r in json.loads((out / "results.json").read_text())["strategies"]}
    # the same computation by hand: the row's law, the benchmark's factory, its initial states and seed
    b = BENCHMARKS["landau_stuart"]
    X0 = b.initial_states(2, 0)
    ref = robustness(lqr(b.plant, b.cost.Q, b.cost.R), b.plant_factory, b.nominal_params, b.orbit_cost, X0,
                     perturb=0.3, n=5, seed=0, steps=12)
    row = rows["lqr"]
    assert row["cost_p90_perturbed"] == ref.cost_p90 and row["unstable_share"] == ref.unstable_share
    assert row["disk_margin"] == ref.disk_margin.to_dict()
    assert row["robustness"]["costs"] == ref.to_dict()["costs"]
    assert f"| {ref.cost_p90:.4f} | {100 * ref.unstable_share:.3g}% | [{ref.disk_margin.gain_min:.3g}, " in md
    mpc = rows["linear_mpc_osqp"]
    assert mpc["disk_margin"] is None and mpc["robustness"]["failed_solve_share"] == 0.0
    assert np.isfinite(mpc["cost_p90_perturbed"])


def test_without_robustness_the_table_has_no_robustness_columns(tmp_path):
    import json

    from kncontrol.cli import main

    out = tmp_path / "plain"
    assert main(["compare", "landau_stuart", "--out", str(out), *ROBUST_ARGS]) == 0
    assert "perturbed" not in (out / "table.md").read_text() and "Robustness" not in (out / "table.md").read_text()
    assert "cost_p90_perturbed" not in (out / "table.csv").read_text()
    assert "cost_p90_perturbed" not in json.loads((out / "results.json").read_text())["strategies"][0]


@pytest.mark.parametrize("argv, message", [
    (["compare", "landau_stuart", "--perturb", "0.2"], "--perturb sets the robustness columns: add --robustness"),
    (["compare", "landau_stuart", "--robustness", "--perturb", "1.5"], "--perturb: expected a number in [0, 1)"),
    (["compare", "landau_stuart", "--robustness-plants", "3"], "--robustness-plants sets the robustness columns"),
])
def test_cli_refuses_bad_robustness_arguments(argv, message, capsys):
    from kncontrol.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_a_benchmark_without_a_factory_has_no_robustness(sibling_file):
    bench = load_target(f"{sibling_file}:bench")
    with pytest.raises(ValueError, match=r"robustness=True needs a benchmark with plant_factory and nominal_params; "
                                         r"'tank_sibling' has none"):
        compare(bench, ["lqr_discrete"], robustness=True, progress=False, figures=False)


def test_benchmark_factory_fields_go_together():
    from kncontrol import QuadraticCost
    from comparisons import Benchmark
    from models import tank

    with pytest.raises(ValueError, match=r"plant_factory and nominal_params go together"):
        Benchmark(tank.plant(), QuadraticCost.create(1, 1), {}, [(-1.0, 1.0)], plant_factory=tank.plant_factory)
    with pytest.raises(ValueError, match=r"nominal_params must be a non-empty 1-D array of finite numbers"):
        Benchmark(tank.plant(), QuadraticCost.create(1, 1), {}, [(-1.0, 1.0)], plant_factory=tank.plant_factory,
                  nominal_params=[0.2, float("nan"), 7.0])


@pytest.mark.parametrize("name", ["cstr", "tank", "pendulum", "van_der_pol", "landau_stuart", "quadruple_tank",
                                  "ball_beam", "maglev", "friction_drive", "cart_pole_friction"])
def test_every_registered_plant_has_a_factory_that_reproduces_it(name):
    import numpy as np

    from comparisons.engine.registry import BENCHMARKS

    b = BENCHMARKS[name]
    nominal = b.plant_factory(b.nominal_params)
    X = b.initial_states(4, 3)
    A = np.random.default_rng(1).uniform(b.plant.a_bounds[:, 0], b.plant.a_bounds[:, 1], (4, b.plant.n_actions))
    np.testing.assert_allclose(nominal.step(X, A), b.plant.step(X, A), rtol=1e-12, atol=1e-14)
    other = b.plant_factory(b.nominal_params * 1.1)                    # a different plant
    assert not np.allclose(other.step(X, A), b.plant.step(X, A), rtol=1e-9, atol=0.0)


def test_orbit_panel_titles_fit_their_panels():
    """The longest row name wraps inside its panel instead of being cut (the Koopman MPC's among them)."""
    from types import SimpleNamespace

    import numpy as np

    from comparisons.engine.outputs import orbit_axes
    from comparisons.engine.outputs import pyplot
    from comparisons.engine.registry import BENCHMARKS

    from comparisons.engine.strategies import default_strategies

    bench = BENCHMARKS["pendulum"]
    names = [s.name for s in default_strategies(bench)]
    longest = max(names, key=len)
    assert any("relift if the lifted recursion is unstable" in n for n in names) and len(longest) > 60
    orbits = {f"k{i}": {"states": np.zeros((2, 5, 2))} for i in range(len(names))}
    rows = [SimpleNamespace(key=f"k{i}", name=n) for i, n in enumerate(names)]
    plt = pyplot()
    fig = orbit_axes(SimpleNamespace(orbits=orbits, rows=rows, benchmark=bench), plt)
    try:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        for ax in fig.axes:
            if ax.get_title():
                title, box = ax.title.get_window_extent(renderer), ax.get_window_extent(renderer)
                assert title.x0 >= box.x0 - 1 and title.x1 <= box.x1 + 1, ax.get_title()
        assert any(ax.get_title().replace("\n", " ") == longest for ax in fig.axes)
    finally:
        plt.close(fig)
