"""Candidate repair (`fdsjax._candidates.deficient`, `repair_candidates`, `fdsjax._pairs.
merge_pairs`, `repair_pairs`): where the feasible candidate pairs admit no complete assignment,
more pairs are searched. Each against a brute-force reference (itertools, sorted lists)."""

from __future__ import annotations

import itertools
import json
import tomllib

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from test_cli import TINY

import fdsjax._pairs as pairs_mod
from fdsjax import PairsProblem, Scenario, plan, plan_document, solve_pairs
from fdsjax._candidates import deficient, repair_candidates
from fdsjax._pairs import merge_pairs, repair_pairs


def _complete(f) -> bool:
    """A matching of min(N, M) feasible pairs exists: brute force over injective maps."""
    n, m = f.shape
    if n <= m:
        return any(all(f[i, p[i]] for i in range(n)) for p in itertools.permutations(range(m), n))
    return any(all(f[p[j], j] for j in range(m)) for p in itertools.permutations(range(n), m))


@pytest.mark.parametrize("n, m, seed", [(3, 3, 0), (4, 4, 1), (3, 5, 2), (5, 3, 3), (5, 5, 4),
                                        (4, 6, 5)])
def test_deficient_finds_a_hall_violator_exactly_when_no_complete_assignment(n, m, seed):
    rng = np.random.default_rng(seed)
    found = {True: 0, False: 0}
    for _ in range(60):
        f = rng.random((n, m)) < rng.uniform(0.15, 0.6)
        got = deficient(f)
        ok = _complete(f)
        found[ok] += 1
        assert (got is None) == ok
        if got is None:
            continue
        side, x = got
        # The side that must be covered, and fewer feasible partners than members.
        assert side in (["uav"] if n < m else ["target"] if n > m else ["uav", "target"])
        a = f if side == "uav" else f.T
        assert x.size >= 1 and len(set(x.tolist())) == x.size
        partners = set(np.nonzero(a[x].any(axis=0))[0].tolist())
        assert len(partners) < x.size
    assert found[True] and found[False]  # both cases were drawn


def test_deficient_picks_the_smaller_side_when_n_equals_m():
    # Mission points 0 and 1 are feasible from UAV 0 alone; every UAV has partners.
    f = np.array([[1, 1, 1, 1], [0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 1, 1]], bool)
    side, x = deficient(f)
    assert side == "target" and x.tolist() == [0, 1]


def _repair_reference(u, t, searched, side, x, k):
    out = []
    for i in range(len(u)):
        d = [(float(np.linalg.norm(u[i] - t[j])), j) for j in range(len(t))]
        new = sorted(e for e in d if not searched[i, e[1]])
        old = sorted(e for e in d if searched[i, e[1]])
        mine = [e for e in new if (e[1] in x if side == "target" else i in x)]
        pick = mine + [e for e in new if e not in mine] + old
        out.append(sorted(j for _, j in pick[:k]))
    return np.array(out)


@pytest.mark.parametrize("side", ["uav", "target"])
def test_repair_candidates_take_the_violators_unsearched_pairs_nearest_first(side):
    rng = np.random.default_rng(7)
    n, m, k = 6, 9, 3
    u = rng.uniform(0, 50, (n, 3))
    t = rng.uniform(0, 50, (m, 3))
    searched = rng.random((n, m)) < 0.5
    searched[0] = True  # UAV 0 has no pair left to search: its K nearest again
    searched[1, :7] = True  # UAV 1 has 2 left, then its nearest searched one
    x = np.array([1, 4, 5])
    got = repair_candidates(u, t, searched, side, x, k)
    assert got.dtype == np.int32 and got.shape == (n, k)
    np.testing.assert_array_equal(got, _repair_reference(u, t, searched, side, set(x.tolist()), k))
    assert all(len(set(r)) == k for r in got.tolist())
    # Every UAV with at least K unsearched pairs searches no pair again.
    for i in range(n):
        if (~searched[i]).sum() >= k:
            assert not searched[i, got[i]].any()


def _tiny(**planner):
    data = tomllib.loads(TINY.format(range0=500))
    data["planner"].update(planner)
    return Scenario.from_dict(data)


def test_repair_searches_more_pairs_until_an_assignment_is_feasible(monkeypatch):
    """Two UAVs, one candidate each (the matching: 0->0, 1->1), and pair (0, 0) infeasible
    by the (stubbed) route checks: no complete assignment. One repair round searches each
    UAV's other mission point, merges them in and stops."""
    from test_growth import _BestOfSample

    s = _tiny(pair_candidates=1)
    solver = _BestOfSample()
    prob = PairsProblem.from_scenario(s)
    truth = np.array([[False, True], [True, True]])
    calls = []

    def fake_check(scenario, p):  # the exact verdict, stubbed: `truth` where searched
        return eqx.tree_at(lambda q: q.feasible, p, jnp.asarray(truth & np.asarray(p.searched)))

    def search(q, k):
        calls.append(np.asarray(q.candidates).tolist())
        return solve_pairs(q, solver, key=k, generations=1)

    monkeypatch.setattr(pairs_mod, "check_pairs", fake_check)
    key = jr.key(3)
    first = fake_check(s, solve_pairs(prob, solver, key=key, generations=1))
    assert np.asarray(first.searched).tolist() == [[True, False], [False, True]]
    out, log = repair_pairs(s, prob, first, search, key)
    assert calls == [[[1], [0]]] and len(log) == 1
    assert log[0]["side"] == "uav" and log[0]["members"] == [0]
    assert np.asarray(out.searched).all()
    np.testing.assert_array_equal(np.asarray(out.feasible), truth)
    assert deficient(np.asarray(out.feasible)) is None
    # The searched pairs of each search, unchanged: the first's and the repair's (its key).
    again = solve_pairs(eqx.tree_at(lambda q: q.candidates, prob, jnp.asarray([[1], [0]])),
                        solver, key=jr.fold_in(key, 1), generations=1)
    for f in ("genes", "length", "trajectory", "rung"):
        a, b, o = (np.asarray(getattr(z, f)) for z in (first, again, out))
        np.testing.assert_array_equal(o[[0, 1], [0, 1]], a[[0, 1], [0, 1]], err_msg=f)
        np.testing.assert_array_equal(o[[0, 1], [1, 0]], b[[0, 1], [1, 0]], err_msg=f)
    # Nothing to repair: no search.
    calls.clear()
    same, log = repair_pairs(s, prob, out, search, key)
    assert calls == [] and log == [] and same is out


def test_merge_pairs_prefers_feasible_then_shorter():
    from test_growth import _BestOfSample

    s = _tiny()
    prob = PairsProblem.from_scenario(s)
    a = solve_pairs(prob, _BestOfSample(), key=jr.key(0), generations=1)
    b = solve_pairs(prob, _BestOfSample(), key=jr.key(1), generations=1)
    fa = jnp.asarray([[True, False], [True, True]])
    fb = jnp.asarray([[False, True], [True, True]])
    a = eqx.tree_at(lambda q: (q.feasible, q.searched), a, (fa, jnp.ones((2, 2), bool)),
                    is_leaf=lambda x: x is None)
    b = eqx.tree_at(lambda q: (q.feasible, q.searched), b,
                    (fb, jnp.asarray([[True, True], [True, False]])), is_leaf=lambda x: x is None)
    out = merge_pairs(a, b)
    la, lb = np.asarray(a.length), np.asarray(b.length)
    # (0,0): only a feasible; (0,1): only b; (1,0): both, the shorter; (1,1): b not searched.
    want_b = np.array([[False, True], [lb[1, 0] < la[1, 0], False]])
    for f in ("length", "genes", "trajectory", "feasible", "history"):
        x, y, o = (np.asarray(getattr(z, f)) for z in (a, b, out))
        np.testing.assert_array_equal(o[want_b], y[want_b], err_msg=f)
        np.testing.assert_array_equal(o[~want_b], x[~want_b], err_msg=f)
    assert np.asarray(out.searched).all()


def test_plan_repairs_candidates_that_leave_no_feasible_assignment():
    """One candidate per UAV (the matching: 0->0, 1->1), and a tall no-fly zone wider than
    UAV 0's domain on its straight line to mission point 0 (no growth): pair (0, 0) cannot be
    feasible, while 0->1 and 1->0 pass beside it. Without the repair the plan flew (0, 0)
    infeasible; with it, one round searches both other pairs and plans 0->1, 1->0."""
    from test_growth import _BestOfSample

    from fdsjax._contract import check_plan_document

    data = tomllib.loads(TINY.format(range0=500))
    data["planner"].update(pair_candidates=1, gradient_polish=False, domain_growth=False)
    data["nofly"] = [{"center": [15, 50], "radius": 12, "height": 1000}]
    s = Scenario.from_dict(data)
    said, timing = [], {}
    r = plan(s, solver=_BestOfSample(), generations=1, progress=said.append, timing=timing)
    assert any("candidate repair 1: 1 UAVs (0)" in m for m in said)
    assert "pairs_repair" in timing["stages"]
    assert np.asarray(r.pairs.searched).all()
    assert not bool(r.pairs.feasible[0, 0])  # through the no-fly zone: never feasible
    d = json.loads(json.dumps(plan_document(r, s, timing=timing)))
    assert check_plan_document(d) == []
    assert d["feasible"] and d["assignment"] == [1, 0]
    assert d["pairs"]["n_searched"] == 4


def test_plan_searches_the_pairs_an_assignment_flies_unsearched(monkeypatch):
    """Every candidate pair feasible, yet the assignment flies pairs never searched (on
    swarm64, seed 1: their placeholders beat separation conflicts of the searched routes).
    Here the first assignment is forced onto the two unsearched pairs (1 candidate per UAV,
    the matching 0->0, 1->1): the plan searches every UAV's unsearched pairs of those
    mission points, assigns again and flies searched routes only."""
    from test_growth import _BestOfSample

    import fdsjax._plan as plan_mod
    from fdsjax._contract import check_plan_document

    s = _tiny(pair_candidates=1, gradient_polish=False, domain_growth=False)
    real = plan_mod.compile_stage
    forced = []

    def compile_stage(fn, *args, **kw):
        stage = real(fn, *args, **kw)
        if fn is not plan_mod._assign_stage:
            return stage

        def run(*a, **kw):
            out = stage(*a, **kw)
            if not forced:  # the first assignment only: both UAVs on unsearched pairs
                forced.append(True)
                out = (jnp.asarray([1, 0], out[0].dtype), *out[1:])
            return out
        return run

    monkeypatch.setattr(plan_mod, "compile_stage", compile_stage)
    said, timing = [], {}
    r = plan(s, solver=_BestOfSample(), generations=1, progress=said.append, timing=timing)
    assert forced and any("the assignment flew 2 mission point(s) on pairs never searched "
                          "(0, 1)" in m for m in said)
    assert "pairs_repair" in timing["stages"] and np.asarray(r.pairs.searched).all()
    d = json.loads(json.dumps(plan_document(r, s, timing=timing)))
    assert check_plan_document(d) == [] and d["pairs"]["n_searched"] == 4
    assert not [v for v in d["violations"] if v["constraint"] == "assignment"]
