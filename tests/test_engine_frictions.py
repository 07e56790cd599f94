"""The frictions a first benchmark file met (issue 24): a file that imports a module beside it, the
generated CLI reference, the regularisation option of the input-state rows, the final "wrote" line."""
import sys

import pytest

from comparisons import compare
from comparisons.engine.benchmark import load_target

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
