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
