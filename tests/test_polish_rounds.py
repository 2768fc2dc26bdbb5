"""Which pairs `plan` polishes above `POLISH_ALL_MAX` (`_plan._polish_rounds`), the final-check
gate of polished routes, and the plan's assignment over the polished matrices; brute-force
references (every injective map UAV -> mission point)."""

from __future__ import annotations

import itertools
import types

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from fdsjax import PairsProblem, Scenario, plan
from fdsjax import _plan
from fdsjax._verify import _radar_distance


def _brute(cost, allowed=None):
    """The injective map rows -> columns minimising (pairs not allowed, summed cost)."""
    n, m = cost.shape
    allowed = np.ones((n, m), bool) if allowed is None else allowed
    best = None
    for cols in itertools.permutations(range(m), n):
        r = np.arange(n)
        key = (int((~allowed[r, cols]).sum()), float(cost[r, cols].sum()))
        if best is None or key < best[0]:
            best = (key, cols)
    return set(int(i) * m + int(j) for i, j in enumerate(best[1]))


def test_lsa_pairs_is_the_brute_force_optimum():
    rng = np.random.default_rng(3)
    for _ in range(20):
        n, m = 4, 6
        length = rng.uniform(10, 20, (n, m))
        ok = rng.random((n, m)) > 0.25
        searched = rng.random((n, m)) > 0.2
        got = set(int(i) for i in _plan._lsa_pairs(length, ok, searched))
        # Reference: fewest pairs not searched, then fewest failing, then the shortest.
        n_s = (~searched).astype(float)
        ref = _brute(length + 1e4 * ~ok + 1e7 * n_s)
        assert got == {i for i in ref if searched.reshape(-1)[i]}


def _stub_run(ratio, calls):
    """A polish stand-in: pair (i, j) shortens to ``ratio[i, j]`` of its length (1: refused)."""
    n, m = ratio.shape

    def run(cur, ids):
        ids = np.asarray(ids)
        calls.append(ids.copy())
        sel = np.zeros(n * m, bool)
        sel[ids] = True
        sel = sel.reshape(n, m)
        acc = sel & (ratio < 1)
        new_len = np.asarray(cur.length) * ratio
        info = types.SimpleNamespace(accepted=acc, length_after=np.where(sel, new_len, 0.0),
                                     checks_ok=sel, violation=np.zeros((n, m)))
        out = types.SimpleNamespace(length=np.where(acc, new_len, cur.length),
                                    feasible=cur.feasible | acc)
        return out, info

    return run


def test_rounds_polish_the_assignment_pairs_first_then_stop_on_the_optimum(monkeypatch):
    rng = np.random.default_rng(0)
    n, m = 6, 9
    L0 = rng.uniform(20, 22, (n, m))
    # Every polish shortens by the same 4 %: the round estimates (DE length x the best ratio
    # seen) are then exact, so the rounds must end on the optimum of the fully polished matrix.
    ratio = np.full((n, m), 0.96)
    pairs = types.SimpleNamespace(length=L0, feasible=np.ones((n, m), bool))
    searched = np.ones((n, m), bool)
    monkeypatch.setattr(_plan, "POLISH_PER_UAV", m)  # a budget of every pair
    calls = []
    new, info, n_calls = _plan._polish_rounds(_stub_run(ratio, calls), pairs, searched)
    B = _plan._round_size(n)
    assert n_calls == len(calls) and all(len(c) == B for c in calls)
    # The first two calls (B = 3) polish exactly the assignment minimising the DE lengths.
    assert set(np.concatenate(calls[:2]).tolist()) == _brute(L0)
    flat = np.concatenate(calls)
    assert len(set(flat.tolist())) == len(flat)  # never a pair twice (B divides the rounds)
    polished = np.asarray(info.polished)
    assert polished.sum() < n * m  # stopped before the budget ...
    final = np.where(polished, L0 * ratio, L0)
    truth = _brute(L0 * ratio)  # ... on the optimum of every pair polished
    assert _brute(final) == truth
    assert all(polished.reshape(-1)[i] for i in truth)
    np.testing.assert_allclose(np.asarray(new.length), final)


def test_rounds_keep_to_the_budget(monkeypatch):
    rng = np.random.default_rng(1)
    n, m = 8, 12
    L0 = rng.uniform(20, 22, (n, m))
    ratio = rng.uniform(0.9, 1.0, (n, m))  # uneven: the estimates keep finding new pairs
    pairs = types.SimpleNamespace(length=L0, feasible=np.ones((n, m), bool))
    searched = rng.random((n, m)) > 0.3
    searched[np.arange(n), np.arange(n)] = True
    calls = []
    _, info, n_calls = _plan._polish_rounds(_stub_run(ratio, calls), pairs, searched)
    polished = np.asarray(info.polished)
    assert polished.sum() <= _plan.POLISH_PER_UAV * n
    assert not (polished & ~searched).any()
    acc = np.asarray(info.accepted)
    assert not (acc & ~polished).any()


def _scenario(n=3):
    d = {
        "name": "three-by-three",
        "min_separation": 0.01,
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 120, 0, 100]},
        "uav": [{"start": [10, 15 + 30 * i, 5], "max_range": 500, "speed": [20, 30 + 5 * i],
                 "max_time": 10, "payload": 1} for i in range(n)],
        "target": [{"position": [110, 20 + 28 * j, 5]} for j in range(n)],
        "radar": [{"center": [60, 50, 0], "radius": 12, "k": 15}],
        "planner": {"population": 10, "generations": 8, "key_points": 3, "samples": 24,
                    "pa": [10, 25, 5], "aux_offset": [5, 0, 2], "groups": 5},
    }
    return Scenario.from_dict(d)


@pytest.fixture(scope="module")
def planned():
    """A 3 x 3 plan with the rounds forced (POLISH_ALL_MAX = 0)."""
    s = _scenario()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_plan, "POLISH_ALL_MAX", 0)
        return s, plan(s)


def test_gate_reverts_a_polished_route_the_final_checks_reject(planned):
    s, got = planned
    sol = got.pairs
    prob = PairsProblem.from_scenario(s)
    traj = np.asarray(sol.trajectory).copy()
    # UAV 1 -> mission point 1 (y 45 -> 48): a "polished" route straight through the radar.
    a, b = traj[1, 1, 0], traj[1, 1, -1]
    t = np.linspace(0, 1, traj.shape[2])[:, None]
    line = a + t * (b - a)
    assert _radar_distance(line, s.radars[0].center)[0] < s.radars[0].radius  # float64 reference
    assert _radar_distance(np.asarray(sol.trajectory[1, 1], np.float64),
                           s.radars[0].center)[0] >= s.radars[0].radius * (1 - 1e-6)
    traj[1, 1] = line
    new = eqx.tree_at(lambda p: p.trajectory, sol, jnp.asarray(traj))
    keep = _plan._polish_gate(s, prob, new, sol, np.ones((3, 3), bool))
    assert not keep[1, 1]  # reverted: the route it replaces passed the checks
    assert keep.sum() == 8  # the others are their own routes: kept


def test_plan_assigns_over_the_polished_matrices(planned):
    """The rounds forced on a 3 x 3: the plan's assignment is the best of the 6 by a reference
    Eq. (11) without separation or order (mu sum d + lam max d / vmax), on the plan's pair
    matrix, which holds the polished lengths."""
    s, got = planned
    info = got.polish
    polished = np.asarray(info.polished)
    assert 0 < polished.sum() <= _plan.POLISH_PER_UAV * 3
    acc = np.asarray(info.accepted)
    assert acc.any() and not (acc & ~polished).any()
    L = np.asarray(got.pairs.length, np.float64)
    before = np.asarray(info.length_before, np.float64)
    assert np.all(L[acc] < before[acc]) and np.array_equal(L[~acc], before[~acc])
    assert np.asarray(got.pairs.feasible).all()
    w = s.unit_weights()
    vmax = np.array([u.speed[1] for u in s.uavs])
    totals = {p: w.mu * L[np.arange(3), p].sum() + w.lam * (L[np.arange(3), p] / vmax).max()
              for p in itertools.permutations(range(3))}
    best = min(totals, key=totals.get)
    assert tuple(int(x) for x in np.asarray(got.perm)) == best
    assert float(got.assignment.total) == pytest.approx(totals[best], rel=1e-5)


def test_polish_ids_and_chunks(planned):
    """`polish(ids=..., chunk=...)`: only the pairs named are polished (a repeat is harmless),
    the others keep their routes bit for bit; chunks of 3 (a remainder of 1) give the routes
    of one vmap up to rounding."""
    from fdsjax import polish

    s, got = planned
    prob = PairsProblem.from_scenario(s)
    sol = got.pairs
    ids = jnp.asarray([0, 4, 8, 8], jnp.int32)
    (a, ia), (b, ib) = (polish(prob, sol, steps=6, ids=ids, chunk=c) for c in (0, 3))
    named = np.zeros(9, bool)
    named[[0, 4, 8]] = True
    named = named.reshape(3, 3)
    for info in (ia, ib):
        np.testing.assert_array_equal(np.asarray(info.polished), named)
        assert not (np.asarray(info.accepted) & ~named).any()
    for new in (a, b):
        np.testing.assert_array_equal(np.asarray(new.trajectory)[~named],
                                      np.asarray(sol.trajectory)[~named])
    np.testing.assert_array_equal(np.asarray(ia.accepted), np.asarray(ib.accepted))
    np.testing.assert_allclose(np.asarray(a.length), np.asarray(b.length), rtol=1e-4)
