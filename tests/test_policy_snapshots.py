import casadi as ca
import numpy as np
import pytest

from kncontrol import ExplicitController, PolicyFamily, Snapshots, sample_snapshots, sample_open_loop
from models import available_models, cstr, get_model, tank


def test_cstr_families_values():
    f2, f3 = cstr.policy_family(2), cstr.policy_family(3)
    X = np.array([[0.1, -0.2], [-0.25, 0.25]])
    np.testing.assert_allclose(f2(X, [0.5, -1.0]).ravel(), 0.5 * X[:, 0] - X[:, 1])
    v = [0.3, 0.2, -0.7]
    ref = 0.3 * X[:, 0] + 0.2 * X[:, 1] - 0.7 * 3 * X[:, 0] / (3 + 2 * X[:, 0])
    np.testing.assert_allclose(f3(X, v).ravel(), ref, rtol=1e-14)
    out = f3.outer(X, [v, [0, 0, 0]])
    assert out.shape == (2, 2, 1)
    np.testing.assert_allclose(out[0, :, 0], ref, rtol=1e-14)
    np.testing.assert_array_equal(out[1], 0.0)


def test_tank_family_and_saturation():
    f = tank.policy_family()
    np.testing.assert_allclose(f([[0.3]], [[0.5]]).ravel(), np.tanh(10 ** 0.5 * 0.3))
    sat = PolicyFamily.linear(1, [(-10, 10)], saturation=(-1, 1))
    np.testing.assert_allclose(sat([[1.0], [0.05]], [[5.0], [5.0]]).ravel(), [1.0, 0.25])


def test_policy_bad_input():
    f = cstr.policy_family(2)
    with pytest.raises(ValueError, match="outside the box"):
        f([[0.1, 0.1]], [2.0, 0.0])
    with pytest.raises(ValueError, match="expected 2 instead of 3"):
        f([[0.1, 0.1]], [[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="inverted"):
        PolicyFamily.linear(2, [(1, -1), (0, 1)])
    with pytest.raises(TypeError, match="unexpected keyword"):
        PolicyFamily(ca.SX.sym("x"), ca.SX.sym("v"), ca.SX.sym("x"), [(0, 1)], colour="red")
    y = ca.SX.sym("y")
    x, v = ca.SX.sym("x"), ca.SX.sym("v")
    with pytest.raises(ValueError, match="neither x nor v"):
        PolicyFamily(x, v, v * y, [(0, 1)])


def test_explicit_controller_roundtrip_bit_for_bit(tmp_path):
    c = cstr.policy_family(3).fixed([-0.502, 0.0654, -0.506], metadata={"source": "test"})
    X = np.random.default_rng(0).uniform(-0.25, 0.25, (50, 2))
    path = c.save(tmp_path / "c.json")
    c2 = ExplicitController.load(path)
    np.testing.assert_array_equal(c(X), c2(X))
    assert c2.metadata["source"] == "test"
    f = c.to_casadi()
    np.testing.assert_allclose(np.asarray(f(X.T)).ravel(), c(X).ravel(), rtol=0, atol=1e-15)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable"):
        ExplicitController.load(tmp_path / "bad.json")
    (tmp_path / "foreign.json").write_text('{"format": "other/1"}')
    with pytest.raises(ValueError, match="expected format"):
        ExplicitController.load(tmp_path / "foreign.json")


@pytest.mark.parametrize("key, value, message", [
    ("n_states", 0, "n_states must be > 0; got 0"),
    ("n_params", 3.0, "n_params must be an integer; got 3.0"),
    ("n_actions", 2, "n_actions is 2 but the expression has 1 actions"),
])
def test_family_description_with_bad_sizes_is_refused(key, value, message):
    import re

    d = cstr.policy_family(3).to_dict()
    back = PolicyFamily.from_dict(d)
    X = np.array([[0.1, -0.2], [-0.25, 0.2]])
    np.testing.assert_array_equal(back(X, [-0.5, 0.2, 0.8]), cstr.policy_family(3)(X, [-0.5, 0.2, 0.8]))
    with pytest.raises(ValueError, match="not a valid policy family description: " + re.escape(message)):
        PolicyFamily.from_dict({**d, key: value})


@pytest.mark.parametrize("method", ["uniform", "sobol", "halton"])
def test_snapshots_deterministic_and_consistent(method):
    p, f = cstr.plant(), cstr.policy_family(2)
    s1 = sample_snapshots(p, f, 64, method=method, seed=7)
    s2 = sample_snapshots(p, f, 64, method=method, seed=7)
    s3 = sample_snapshots(p, f, 64, method=method, seed=8)
    for k in ("x", "v", "a", "y"):
        np.testing.assert_array_equal(getattr(s1, k), getattr(s2, k))
    assert not np.array_equal(s1.x, s3.x)
    assert s1.x.shape == (64, 2) and s1.v.shape == (64, 2) and s1.a.shape == (64, 1)
    np.testing.assert_allclose(s1.a.ravel(), np.sum(s1.x * s1.v, axis=1), rtol=1e-14)
    np.testing.assert_allclose(s1.y, p.step(s1.x, s1.a), rtol=0, atol=0)
    assert np.all(np.abs(s1.x) <= 0.25) and np.all(np.abs(s1.v) <= 1)


def test_snapshots_grid_save_load_and_fill_distance(tmp_path):
    p, f = tank.plant(), tank.policy_family()
    s = sample_snapshots(p, f, 121, method="grid")
    # an 11 x 11 grid over [-2, 2] x [-1, 1]: spacing (0.4, 0.2); fill distance is half the cell diagonal
    assert s.fill_distance(n_probe=40000) == pytest.approx(0.5 * np.hypot(0.4, 0.2), rel=0.02)
    path = s.save(tmp_path / "snap")
    s2 = Snapshots.load(path)
    np.testing.assert_array_equal(s.y, s2.y)
    assert s2.meta["plant"] == "tank" and s2.data_hash() == s.data_hash()
    with pytest.raises(ValueError, match="perfect 2-th power"):
        sample_snapshots(p, f, 120, method="grid")
    with pytest.raises(ValueError, match="method must be one of"):
        sample_snapshots(p, f, 10, method="lhs")


def test_open_loop_snapshots():
    p = cstr.plant()
    s = sample_open_loop(p, 50, seed=1)
    assert s.kind == "open-loop" and s.v is None
    np.testing.assert_allclose(s.y, p.step(s.x, s.a), rtol=0, atol=0)
    assert np.all(np.abs(s.a) <= 1)


def test_snapshots_bad_input():
    p = cstr.plant()
    with pytest.raises(ValueError, match="maps 1 states"):
        sample_snapshots(p, tank.policy_family(), 10)
    with pytest.raises(TypeError, match="n must be an integer"):
        sample_snapshots(p, cstr.policy_family(), 10.5)
    with pytest.raises(TypeError, match="unexpected keyword"):
        sample_snapshots(p, cstr.policy_family(), 10, sede=1)


def test_model_registry():
    assert {"tank", "cstr", "landau_stuart"} <= set(available_models())
    assert get_model("landau-stuart").plant().n_states == 1
    with pytest.raises(ValueError, match="unknown model name 'cstrr'.*did you mean 'cstr'"):
        get_model("cstrr")
    for name in available_models():
        m = get_model(name)
        p = m.plant()
        np.testing.assert_allclose(p.step(np.zeros(p.n_states), np.zeros(p.n_actions)), 0.0, atol=1e-14)
        assert m.__doc__ and len(m.__doc__) > 40


def test_snapshots_clip_actions_like_simulate():
    """y = F(x, clip(u(x | v))): the applied (clipped) actions are stored, and meta says so."""
    p = cstr.plant()                                             # A = [-1, 1]
    f = PolicyFamily.linear(2, [(-8.0, 8.0)] * 2)
    s = sample_snapshots(p, f, 300, seed=4)
    raw = s.x[:, :1] * s.v[:, :1] + s.x[:, 1:] * s.v[:, 1:]     # u = v . x by hand
    np.testing.assert_allclose(s.a, np.clip(raw, -1.0, 1.0), rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(s.y, p.step(s.x, s.a))
    # the same step as simulate takes from the same state with the same law
    for i in range(3):
        sim = p.simulate(s.x[i], f.fixed(s.v[i]), 1)
        np.testing.assert_array_equal(sim.actions[0, 0], s.a[i])
        np.testing.assert_array_equal(sim.states[0, 1], s.y[i])
    n_sat = int(np.sum(np.abs(raw) > 1))
    assert 0 < n_sat < 300
    assert (s.meta["clip"], s.meta["a_bounds"], s.meta["clipped"]) == (True, [[-1.0, 1.0]], n_sat)
    u = sample_snapshots(p, f, 300, seed=4, clip=False)
    np.testing.assert_array_equal(u.x, s.x)
    np.testing.assert_allclose(u.a, raw, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(u.y, p.step(u.x, u.a))
    assert (u.meta["clip"], u.meta["clipped"]) == (False, 0)
    with pytest.raises(TypeError, match="clip must be True or False; got 1"):
        sample_snapshots(p, f, 10, clip=1)


@pytest.mark.parametrize("name", ["tank", "cstr", "landau_stuart", "van_der_pol", "pendulum"])
def test_clipping_leaves_the_existing_models_data_unchanged(name):
    """Their families never leave the action box, so clip=True changes no snapshot (nor its hash)."""
    m = get_model(name)
    p = m.plant()
    fams = [m.default_family()] + ([m.policy_family(3)] if name == "cstr" else [])
    for f in fams:
        a = sample_snapshots(p, f, 2000, method="sobol", seed=0)
        b = sample_snapshots(p, f, 2000, method="sobol", seed=0, clip=False)
        assert a.meta["clipped"] == 0 and a.data_hash() == b.data_hash()
