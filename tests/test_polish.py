"""Gradient polish: shorter routes that still keep every constraint, never worse than the DE."""

from __future__ import annotations

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from fdsjax import ADEA, PairsProblem, Scenario, polish, solve_pairs
from fdsjax._verify import _nofly_distance, _radar_distance, max_turn_deg


def _scenario():
    d = {
        "name": "radar-and-zone",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 120, 0, 100]},
        "uav": [{"start": [10, 50, 5], "max_range": 500, "speed": [20, 30], "max_time": 10,
                 "payload": 1},
                {"start": [10, 20, 5], "max_range": 500, "speed": [20, 30], "max_time": 10,
                 "payload": 1}],
        "target": [{"position": [110, 50, 5]}, {"position": [110, 25, 8]}],
        "radar": [{"center": [60, 50, 0], "radius": 15, "k": 15}],
        "nofly": [{"center": [60, 22], "radius": 6, "height": 30}],
        "planner": {"population": 10, "generations": 30, "key_points": 4, "pa": [10, 25, 5],
                    "aux_offset": [5, 0, 2], "groups": 5, "weights": {"threat": 10.0},
                    "max_turn_deg": 60},
    }
    return Scenario.from_dict(d)


@pytest.fixture(scope="module")
def solved():
    s = _scenario()
    prob = PairsProblem.from_scenario(s)
    sol = solve_pairs(prob, ADEA(population=10, groups=5), key=jr.key(0), generations=30)
    return s, prob, sol


def _independent_ok(s, traj, ctrl):
    """float64 numpy checks (the verifier's own code) of one route: threats, ground, turn."""
    t = np.asarray(traj, np.float64)
    ok = all(_radar_distance(t, r.center)[0] >= r.radius * (1 - 1e-4) for r in s.radars)
    ok &= all(_nofly_distance(t, z.center, z.height)[0] >= z.radius * (1 - 1e-4) for z in s.nofly)
    ok &= bool(t[:, 2].min() >= -1e-4) and t[:, 2].max() <= s.planner.ceiling + 1e-4
    return ok and max_turn_deg(np.asarray(ctrl, np.float64)) <= s.planner.max_turn_deg + 1e-3


def test_polish_shortens_feasible_routes_and_never_worsens(solved):
    s, prob, sol = solved
    new, info = polish(prob, sol, steps=300, mu=jnp.asarray([1e2, 1e7]))
    acc = np.asarray(info.accepted)
    assert acc.sum() >= 3  # the DE's 30 generations leave slack on most pairs
    before, after = np.asarray(sol.length), np.asarray(new.length)
    assert np.all(after[acc] < before[acc])
    assert np.all(after <= before) or not np.all(np.asarray(sol.feasible))
    for i in range(2):
        for j in range(2):
            if acc[i, j]:
                assert _independent_ok(s, new.trajectory[i, j], new.control_points[i, j])
                assert bool(new.feasible[i, j])
                # reported length = the flown polyline's length
                seg = np.linalg.norm(np.diff(np.asarray(new.trajectory[i, j], np.float64), axis=0), axis=1)
                assert float(new.length[i, j]) == pytest.approx(seg.sum(), rel=1e-5)
            else:  # the DE's route stands, bit for bit
                np.testing.assert_array_equal(np.asarray(new.trajectory[i, j]),
                                              np.asarray(sol.trajectory[i, j]))
    # The endpoints and the departure point (U, A) and T are untouched.
    np.testing.assert_array_equal(np.asarray(new.control_points[:, :, :2]),
                                  np.asarray(sol.control_points[:, :, :2]))
    np.testing.assert_array_equal(np.asarray(new.control_points[:, :, -1]),
                                  np.asarray(sol.control_points[:, :, -1]))


def test_a_candidate_that_breaks_a_constraint_is_refused(solved):
    s, prob, sol = solved
    # Penalties switched off: the descent cuts straight through the radar and the zone.
    new, info = polish(prob, sol, steps=300, mu=jnp.asarray([1e-9, 1e-9]))
    ok = np.asarray(info.checks_ok)
    assert not ok[0, 0]  # UAV 0 -> mission point 0 flies straight through the radar
    assert np.all(np.asarray(info.accepted) <= ok)
    for i in range(2):
        for j in range(2):
            if not ok[i, j]:
                np.testing.assert_array_equal(np.asarray(new.trajectory[i, j]),
                                              np.asarray(sol.trajectory[i, j]))
    # ... and the candidate really was shorter (so length alone would have taken it).
    assert float(info.length_after[0, 0]) < float(info.length_before[0, 0])


def test_coarse_to_fine_descent_keeps_every_check(solved):
    """coarse: descend on 20 of the report's samples, refine the best 2 starts on all 200."""
    s, prob, sol = solved
    fine, _ = polish(prob, sol, steps=300, mu=jnp.asarray([1e2, 1e7]))
    new, info = polish(prob, sol, steps=300, mu=jnp.asarray([1e2, 1e7]), coarse=20, refine=40,
                       keep=2)
    acc = np.asarray(info.accepted)
    assert acc.sum() >= 3
    for i in range(2):
        for j in range(2):
            if acc[i, j]:  # judged on the report's own 200 samples, like the full descent
                assert _independent_ok(s, new.trajectory[i, j], new.control_points[i, j])
                assert new.trajectory.shape[2] == 200
            else:
                np.testing.assert_array_equal(np.asarray(new.trajectory[i, j]),
                                              np.asarray(sol.trajectory[i, j]))
    # As short as the full-sample descent, within 0.2 % per pair (it ends on all samples).
    np.testing.assert_allclose(np.asarray(new.length), np.asarray(fine.length), rtol=2e-3)


def test_coarse_needs_two_samples(solved):
    _, prob, sol = solved
    with pytest.raises(ValueError, match="coarse"):
        polish(prob, sol, steps=3, coarse=1)


def test_classic_emitters_give_the_same_polish_to_rounding(solved):
    """`polish` compiles with POLISH_OPTIONS (XLA's classic CPU emitters: a cheaper compile,
    floats changed by rounding). Against the fusion emitters, named explicitly (the suite's
    XLA_FLAGS may set either): the same routes accepted and refused, every accepted route of
    both passing the float64 checks, lengths within 1e-3 relative. Not closer: 300 descent
    steps against penalties up to 1e7 amplify the first rounding difference (measured here:
    up to 3.2e-4 per pair, the totals 410.74 / 410.77 km)."""
    import jax

    from fdsjax import _xla

    if jax.default_backend() != "cpu":
        pytest.skip("CPU-only options")
    s, prob, sol = solved
    assert polish.xla_options["xla_cpu_use_fusion_emitters"] is False
    fused = _xla.filter_jit(polish._fn, options={"xla_cpu_use_fusion_emitters": True})
    assert fused.xla_options["xla_cpu_use_fusion_emitters"] is True
    mu = jnp.asarray([1e2, 1e7])
    (a, ia), (b, ib) = (f(prob, sol, steps=300, mu=mu) for f in (polish, fused))
    np.testing.assert_array_equal(np.asarray(ia.accepted), np.asarray(ib.accepted))
    np.testing.assert_array_equal(np.asarray(ia.checks_ok), np.asarray(ib.checks_ok))
    np.testing.assert_allclose(np.asarray(a.length), np.asarray(b.length), rtol=1e-3)
    acc = np.asarray(ia.accepted)
    assert acc.sum() >= 3
    for i, j in zip(*np.nonzero(acc)):
        for r in (a, b):
            assert _independent_ok(s, r.trajectory[i, j], r.control_points[i, j])
