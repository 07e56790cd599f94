"""The registered benchmarks: :data:`BENCHMARKS`, a name -> :class:`Benchmark` mapping built lazily.

``BENCHMARKS["cstr"]`` is the paper's table (unchanged); ``tank``, ``pendulum``,
``van_der_pol``, ``landau_stuart``, ``quadruple_tank``, ``ball_beam`` and the three hard plants
``maglev``, ``friction_drive`` and ``cart_pole_friction`` (m = 2000 snapshots) use the
families, costs and boxes of the plants' modules in ``models/`` (the same as
``comparisons/studies/synthesis_suite.py`` where it has them) and the
default strategy set. Each benchmark is built on first access and kept.

Examples
--------
>>> from comparisons.engine.registry import BENCHMARKS
>>> list(BENCHMARKS)[:3]
['cstr', 'tank', 'pendulum']
>>> BENCHMARKS["pendulum"].cost.horizon
40
"""
from __future__ import annotations

from collections.abc import Mapping

__all__ = ["BENCHMARKS", "Registry"]


def _factory(mod) -> dict:
    """The model's perturbed plants for the robustness columns: ``plant_factory`` and ``nominal_params``."""
    return {"plant_factory": mod.plant_factory, "nominal_params": mod.nominal_params()}


def _tank():
    from kncontrol.systems.cost import QuadraticCost
    from models import tank

    from comparisons.engine.benchmark import Benchmark

    return Benchmark(tank.plant(), QuadraticCost.create(1, 1, Q=1.0, R=1.0, Qf=0.0, horizon=40),
                     {"tanh": tank.policy_family()}, [(-1.8, 1.8)], name="tank", **_factory(tank),
                     description="liquid-storage tank (paper §4.3), discrete-time, tanh law family")


def _two_state(mod, name, description, m=1000):
    from kncontrol.systems.cost import QuadraticCost

    from comparisons.engine.benchmark import Benchmark

    p = mod.plant()
    return Benchmark(p, QuadraticCost.create(2, 1, Q=1.0, R=1.0, Qf=3.0, horizon=40),
                     {"linear": mod.default_family()}, p.x_bounds, name=name, m=m, description=description,
                     **_factory(mod))


def _pendulum():
    from models import pendulum

    return _two_state(pendulum, "pendulum", "inverted pendulum about upright, saturated linear law")


def _van_der_pol():
    from models import van_der_pol

    return _two_state(van_der_pol, "van_der_pol", "controlled Van der Pol oscillator, saturated linear law")


def _landau_stuart():
    from kncontrol.systems.cost import QuadraticCost
    from models import landau_stuart

    from comparisons.engine.benchmark import Benchmark

    p = landau_stuart.plant()
    # the running cost 4 x^2 + a^2 of the paper's optimal-gain problem (§1.2)
    return Benchmark(p, QuadraticCost.create(1, 1, Q=4.0, R=1.0, Qf=4.0, horizon=40),
                     {"sat_gain": landau_stuart.default_family()}, p.x_bounds, name="landau_stuart",
                     **_factory(landau_stuart),
                     description="Landau-Stuart (paper §1.1-1.2), saturated gain a = -sat(k x)")


def _four_state(mod, name, description, m=1000, key="lqr_box"):
    from comparisons.engine.benchmark import Benchmark

    return Benchmark(mod.plant(), mod.default_cost(), {key: mod.default_family()}, mod.X0_BOUNDS,
                     name=name, m=m, description=description, **_factory(mod))


def _quadruple_tank():
    from models import quadruple_tank

    return _four_state(quadruple_tank, "quadruple_tank",
                       "Johansson's quadruple tank (4 states, 2 pumps), linear law in a box about LQR")


def _ball_beam():
    from models import ball_beam

    return _four_state(ball_beam, "ball_beam", "ball and beam (4 states), linear law in a box about LQR")


def _maglev():
    from models import maglev

    return _four_state(maglev, "maglev", "magnetic levitation (Quanser MAGLEV, 3 states, open-loop unstable), "
                       "saturating linear law in a box about LQR", m=2000)


def _friction_drive():
    from models import friction_drive

    return _four_state(friction_drive, "friction_drive", "positioning drive with Coulomb friction and an input "
                       "dead zone, linear law plus friction compensation", m=2000, key="lqr_box_coulomb")


def _cart_pole_friction():
    from models import cart_pole_friction

    return _four_state(cart_pole_friction, "cart_pole_friction", "cart-pole about upright with cart Coulomb "
                       "friction and a dead-zone force, linear law in a box about LQR", m=2000)


def _cstr():
    from comparisons.engine.cstr import cstr_benchmark

    return cstr_benchmark()


_FACTORIES = {
    "cstr": (_cstr, "CSTR, series reaction (paper Table 1): the paper's 11 rows; --peers adds the peers' rows"),
    "tank": (_tank, "liquid-storage tank (paper §4.3), discrete-time, tanh law family"),
    "pendulum": (_pendulum, "inverted pendulum about upright, saturated linear law"),
    "van_der_pol": (_van_der_pol, "controlled Van der Pol oscillator, saturated linear law"),
    "landau_stuart": (_landau_stuart, "Landau-Stuart (paper §1.1-1.2), saturated gain a = -sat(k x)"),
    "quadruple_tank": (_quadruple_tank, "Johansson's quadruple tank (4 states, 2 pumps), linear law about LQR"),
    "ball_beam": (_ball_beam, "ball and beam (4 states), linear law in a box about LQR"),
    "maglev": (_maglev, "magnetic levitation (Quanser MAGLEV), open-loop unstable, saturating linear law about LQR"),
    "friction_drive": (_friction_drive, "positioning drive, Coulomb friction + input dead zone, law with friction "
                       "compensation"),
    "cart_pole_friction": (_cart_pole_friction, "cart-pole with cart Coulomb friction and a dead-zone force, "
                           "linear law about LQR"),
}


class Registry(Mapping):
    """Name -> Benchmark, each built on first access (building a plant compiles CasADi functions)."""

    def __init__(self, factories: dict):
        self._factories = dict(factories)
        self._built: dict = {}

    def __getitem__(self, name):
        if name not in self._factories:
            raise KeyError(f"no benchmark {name!r}; registered: {list(self._factories)}")
        if name not in self._built:
            from comparisons.engine.benchmark import BenchmarkSource, with_source

            self._built[name] = with_source(self._factories[name][0](), BenchmarkSource("registry", name))
        return self._built[name]

    def __iter__(self):
        return iter(self._factories)

    def __len__(self):
        return len(self._factories)

    def __contains__(self, name):
        return name in self._factories

    def description(self, name: str) -> str:
        """The one-line description (without building the benchmark)."""
        return self._factories[name][1]

    def __repr__(self):
        return f"Registry({list(self._factories)})"


BENCHMARKS = Registry(_FACTORIES)
