"""Closed-loop trajectory sampling: rows are plant.simulate steps, seeded, truncated at the state box."""
import casadi as ca
import numpy as np
import pytest

from kncontrol import KoopmanNemytskii, Plant, PolicyFamily, Snapshots
from kncontrol.learning.diagnostics import multistep_errors
from kncontrol.data.snapshots import Orbit, sample_trajectories
from models import cstr, quadruple_tank


def _check_against_simulate(p, f, s, steps):
    """Every orbit of ``s`` is, bit for bit, plant.simulate of family.fixed(v) from its x0."""
    n_seen = 0
    for o in s.orbits():
        T = o.actions.shape[0]
        sim = p.simulate(o.x0, f.fixed(o.v), steps)
        np.testing.assert_array_equal(o.states, sim.states[0, : T + 1])
        np.testing.assert_array_equal(o.actions, sim.actions[0, :T])
        n_seen += 1
    return n_seen


def test_rows_are_simulate_steps_with_clipping():
    """A gain box wide enough to saturate the CSTR's actions: the rows hold the clipped actions."""
    p = cstr.plant()
    f = PolicyFamily.linear(2, [(-8.0, 8.0), (-8.0, 8.0)])
    s = sample_trajectories(p, f, n_orbits=12, steps=15, seed=3, x_bounds=[(-0.2, 0.2), (-0.2, 0.2)])
    assert s.kind == "closed-loop" and s.meta["clip"] is True and s.meta["a_bounds"] == [[-1.0, 1.0]]
    assert s.meta["clipped"] > 0 and np.all(np.abs(s.a) <= 1.0)
    assert _check_against_simulate(p, f, s, 15) == 12
    # y is the successor under the clipped action, x inside the plant's box on every row
    np.testing.assert_array_equal(s.y, p.step_unchecked(s.x, s.a))
    np.testing.assert_array_equal(s.a, np.clip(f(s.x, s.v), -1, 1))
    assert np.all(np.abs(s.x) <= 0.25)
    # the meta counts the rows whose action was changed
    assert s.meta["clipped"] == int(np.sum(np.abs(f(s.x, s.v)) > 1))


def test_rows_are_simulate_steps_two_actions():
    p, f = quadruple_tank.plant(), quadruple_tank.default_family()
    s = sample_trajectories(p, f, n_orbits=5, steps=40, seed=0, x_bounds=quadruple_tank.X0_BOUNDS)
    assert (s.n, s.meta["truncated"], s.a.shape) == (200, 0, (200, 2))
    assert _check_against_simulate(p, f, s, 40) == 5
    # rows are orbit-major and consecutive in time
    np.testing.assert_array_equal(s.orbit, np.repeat(np.arange(5), 40))
    np.testing.assert_array_equal(s.x[1:40], s.y[:39])


def test_unclipped_trajectories():
    p = cstr.plant()
    f = PolicyFamily.linear(2, [(-8.0, 8.0), (-8.0, 8.0)])
    s = sample_trajectories(p, f, n_orbits=6, steps=4, seed=0, clip=False, x_bounds=[(-0.05, 0.05)] * 2)
    assert s.meta["clip"] is False and s.meta["clipped"] == 0
    np.testing.assert_array_equal(s.a, f(s.x, s.v))
    for o in s.orbits():
        sim = p.simulate(o.x0, f.fixed(o.v), o.actions.shape[0], clip=False)
        np.testing.assert_array_equal(o.states, sim.states[0])


def test_seeds_reproduce_and_differ():
    p, f = cstr.plant(), cstr.policy_family(2)
    a = sample_trajectories(p, f, 6, 10, seed=11, method="sobol")
    b = sample_trajectories(p, f, 6, 10, seed=11, method="sobol")
    c = sample_trajectories(p, f, 6, 10, seed=12, method="sobol")
    for k in ("x", "v", "a", "y", "orbit"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert a.data_hash() == b.data_hash() != c.data_hash()
    assert not np.array_equal(a.x[a.orbit == 0][0], c.x[c.orbit == 0][0])
    # the initial states and policies are the draw of the joint box
    from kncontrol.data.snapshots import sample_box

    Z = sample_box(np.vstack([p.x_bounds, f.bounds]), 6, "sobol", 11)
    batch = a.orbit_batch(1)                             # every orbit has at least one row
    np.testing.assert_array_equal(batch.x0, Z[:, :2])
    np.testing.assert_array_equal(batch.v, Z[:, 2:])


def test_truncation_at_the_state_box():
    """x+ = 2 x + a with a = v x: |x_t| = |2 + v|^t |x0| leaves [-1, 1] at a step known in closed form."""
    x, a = ca.SX.sym("x"), ca.SX.sym("a")
    p = Plant.discrete(x, a, 2 * x + a, x_bounds=(-1, 1), a_bounds=(-10, 10), name="doubling")
    f = PolicyFamily.linear(1, [(-1.5, 0.5)])
    steps = 12
    s = sample_trajectories(p, f, n_orbits=30, steps=steps, seed=5)
    X0, V = s.orbit_batch(1).x0[:, 0], s.orbit_batch(1).v[:, 0]
    # x_t = (2 + v)^t x0; rows are kept while |x_t| <= 1, so an orbit has min(steps, first t with |x_t| > 1) rows
    rows = []
    for x0, v in zip(X0, V):
        t = 0
        while t < steps and abs((2 + v) ** t * x0) <= 1:
            t += 1
        rows.append(t)
    counts = np.bincount(s.orbit, minlength=30)
    np.testing.assert_array_equal(counts, rows)
    assert s.meta["truncated"] == sum(r < steps for r in rows) > 0
    assert 0 < sum(r == steps for r in rows)            # some orbits (|2 + v| <= 1) are never cut
    assert np.all(np.abs(s.x) <= 1)                       # a model learned on these rows stays in its box
    for o in s.orbits():                                  # the rows kept are the true orbit
        sim = p.simulate(o.x0, f.fixed(o.v), steps)
        T = o.actions.shape[0]
        np.testing.assert_allclose(o.states[:, 0], sim.states[0, : T + 1, 0], rtol=1e-15)
    # orbit_batch: only the orbits with at least `steps` rows
    full = s.orbit_batch()
    np.testing.assert_array_equal(full.index, np.flatnonzero(np.array(rows) == steps))


@pytest.mark.filterwarnings("ignore:KoopmanNemytskii. the regularised Gram matrix is ill-conditioned")
def test_fit_and_validate_on_trajectories():
    """Trajectory data trains KN directly, and its orbit batch is the truth multistep_errors simulates."""
    p, f = cstr.plant(), cstr.policy_family(2)
    train = sample_trajectories(p, f, n_orbits=20, steps=15, seed=0)
    model = KoopmanNemytskii().fit(train, family=f)
    np.testing.assert_array_equal(model.state_box_, p.x_bounds)      # meta["box"]: the rows' box
    assert model.data_hash_ == train.data_hash()
    val = sample_trajectories(p, f, n_orbits=6, steps=10, seed=1).orbit_batch(10)
    pred = model.rollout(val.x0, val.v, 10)
    errs = multistep_errors(model, p, f, val.x0, val.v, [10])
    np.testing.assert_allclose(errs[10], np.linalg.norm(pred[:, 10] - val.states[:, 10], axis=1), rtol=1e-12)
    # the learned model follows the held-out orbits: error under 10% of the initial state at t = 10
    assert np.all(errs[10] < 0.1 * np.linalg.norm(val.x0, axis=1))


def test_orbit_field_hash_save_load(tmp_path):
    p, f = cstr.plant(), cstr.policy_family(2)
    s = sample_trajectories(p, f, 3, 4, seed=0)
    plain = Snapshots(s.x, s.v, s.a, s.y, s.kind, dict(s.meta))
    assert plain.data_hash() != s.data_hash()              # the orbit index is part of the data
    import hashlib

    h = hashlib.sha256(s.x.tobytes() + s.v.tobytes() + s.a.tobytes() + s.y.tobytes()
                       + s.orbit.astype(np.int64).tobytes())
    assert s.data_hash() == h.hexdigest()[:16]
    back = Snapshots.load(s.save(tmp_path / "traj"))
    np.testing.assert_array_equal(back.orbit, s.orbit)
    assert back.data_hash() == s.data_hash() and back.meta == s.meta
    assert [o.index for o in back.orbits()] == [0, 1, 2]
    assert Snapshots.load(plain.save(tmp_path / "plain")).orbit is None
    assert "n_orbits=3" in repr(s)


def test_orbits_bad_input():
    p, f = cstr.plant(), cstr.policy_family(2)
    s = sample_trajectories(p, f, 3, 4, seed=0)
    with pytest.raises(ValueError, match="no orbit index"):
        next(Snapshots(s.x, s.v, s.a, s.y).orbits())
    with pytest.raises(ValueError, match="Snapshots.orbit must be 1-D with 12 entries like x; got shape \\(11,\\)"):
        Snapshots(s.x, s.v, s.a, s.y, orbit=s.orbit[:11])
    with pytest.raises(ValueError, match="integer orbit indices"):
        Snapshots(s.x, s.v, s.a, s.y, orbit=s.orbit + 0.5)
    perm = np.r_[4:8, 0:4, 8:12]
    swapped = Snapshots(s.x[perm], s.v[perm], s.a[perm], s.y[perm], orbit=np.array([1, 1, 1, 1, 0, 0, 0, 0, 2, 2, 2, 2]))
    assert [o.index for o in swapped.orbits()] == [1, 0, 2]  # contiguous runs in any order are fine
    split = Snapshots(s.x, s.v, s.a, s.y, orbit=np.array([0, 0, 1, 1, 1, 1, 0, 0, 2, 2, 2, 2]))
    with pytest.raises(ValueError, match="must be contiguous"):
        list(split.orbits())
    rev = np.r_[3:-1:-1, 4:12]
    with pytest.raises(ValueError, match="orbit 0 .rows 0..3. is not a chain of consecutive steps"):
        list(Snapshots(s.x[rev], s.v[rev], s.a[rev], s.y[rev], orbit=s.orbit).orbits())
    with pytest.raises(ValueError, match="steps is needed"):
        Snapshots(s.x, s.v, s.a, s.y, orbit=s.orbit).orbit_batch()
    assert isinstance(s.orbit_batch(2), Orbit) and s.orbit_batch(5).index.shape == (0,)


@pytest.mark.parametrize("kwargs,exc,match", [
    (dict(n_orbits=0), ValueError, "n_orbits must be > 0; got 0"),
    (dict(steps=2.5), TypeError, "steps must be an integer; got 2.5"),
    (dict(clip="yes"), TypeError, "clip must be True or False; got 'yes'"),
    (dict(x_bounds=[(-0.5, 0.5), (-0.25, 0.25)]), ValueError,
     r"x_bounds must lie inside the plant's state box \[\[-0.25, 0.25\], \[-0.25, 0.25\]\]; dimension 0 is \[-0.5, 0.5\]"),
    (dict(v_bounds=[(-1, 1)]), ValueError, "v_bounds must have 2 .low, high. pairs; got 1"),
    (dict(method="lhs"), ValueError, "method must be one of"),
    (dict(orbits=3), TypeError, "unexpected keyword"),
])
def test_sample_trajectories_bad_input(kwargs, exc, match):
    args = dict(n_orbits=3, steps=4)
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        sample_trajectories(cstr.plant(), cstr.policy_family(2), **args)


def test_sample_trajectories_checks_the_pair():
    from models import tank

    with pytest.raises(ValueError, match="maps 1 states"):
        sample_trajectories(cstr.plant(), tank.policy_family(), 3, 4)
