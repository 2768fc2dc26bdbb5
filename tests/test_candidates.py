"""Candidate pairs (``planner.pair_candidates``): which pairs are searched, that the others are
never feasible nor chosen, that searching every pair through the candidate path is the
all-pairs search bit for bit, and the setting's errors."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from test_cli import TINY

from fdsjax import PairsProblem, Scenario, ScenarioError, plan, plan_document, solve_pairs
from fdsjax._candidates import (
    AUTO_ALL_UP_TO,
    AUTO_K,
    COLUMN_UAVS,
    candidate_pairs,
    candidates_per_uav,
)
from fdsjax._contract import check_plan_document
from fdsjax._pairs import check_pairs
from fdsjax._plan import plan_violations

ROOT = Path(__file__).resolve().parents[1]


def _reference(u, t, k):
    """K nearest by (distance, index), the brute-force distance-optimal matching's pair in
    place of the K-th nearest; itertools over every injective map, no scipy."""
    n, m = len(u), len(t)
    d = [[float(np.sqrt(sum((a - b) ** 2 for a, b in zip(u[i], t[j])))) for j in range(m)]
         for i in range(n)]
    if n <= m:
        best = min(itertools.permutations(range(m), n),
                   key=lambda p: sum(d[i][p[i]] for i in range(n)))
        match = list(enumerate(best))
    else:
        best = min(itertools.permutations(range(n), m),
                   key=lambda p: sum(d[p[j]][j] for j in range(m)))
        match = [(i, j) for j, i in enumerate(best)]
    out = []
    for i in range(n):
        near = sorted(range(m), key=lambda j: (d[i][j], j))[:k]
        for a, j in match:
            if a == i and j not in near:
                near[-1] = j
        out.append(sorted(near))
    return np.array(out), match


@pytest.mark.parametrize("n, m, k, seed", [(5, 7, 2, 0), (6, 6, 1, 1), (4, 8, 3, 2), (7, 4, 2, 3),
                                           (6, 9, 9, 4)])
def test_candidates_are_the_k_nearest_and_the_distance_optimal_matching(n, m, k, seed):
    rng = np.random.default_rng(seed)
    u, t = rng.uniform(0, 10, (n, 3)), rng.uniform(0, 10, (m, 3))
    got = candidate_pairs(u, t, k, column_uavs=0)
    want, match = _reference(u, t, k)
    assert got.dtype == np.int32 and got.shape == (n, k)
    np.testing.assert_array_equal(got, want)
    assert all(len(set(r)) == k for r in got.tolist())
    # A complete matching among the candidates (every UAV, or every mission point when N > M).
    assert all(j in got[i] for i, j in match) and len(match) == min(n, m)


@pytest.mark.parametrize("n, m, k, seed", [(5, 7, 2, 0), (6, 6, 1, 1), (4, 8, 3, 2), (7, 4, 2, 3),
                                           (12, 20, 4, 5), (20, 30, 5, 6), (9, 9, 3, 7)])
def test_every_mission_point_is_searched_by_its_column_uavs_where_slots_allow(n, m, k, seed):
    # UAVs in a cloud, mission points spread wide: several are among nobody's K nearest.
    rng = np.random.default_rng(seed)
    u = np.c_[rng.normal(20, 2, (n, 2)), rng.uniform(0, 1, n)]
    t = np.c_[rng.uniform(0, 100, (m, 2)), rng.uniform(0, 1, m)]
    got = candidate_pairs(u, t, k)
    # The rule without columns (checked against the brute-force reference above) and scipy's
    # matching (the brute force is too slow at these sizes).
    old = candidate_pairs(u, t, k, column_uavs=0)
    d = np.linalg.norm(u[:, None] - t[None], axis=-1)
    match = list(zip(*(x.tolist() for x in linear_sum_assignment(d))))
    assert got.dtype == np.int32 and got.shape == (n, k)
    assert all(len(set(r)) == k for r in got.tolist())
    assert all(j in got[i] for i, j in match)  # the complete matching is kept
    c = min(COLUMN_UAVS, n)
    cover = np.bincount(got.ravel(), minlength=m)
    mine = dict(match)
    for j in np.nonzero(cover < c)[0]:
        # Short of c only where no UAV outside could give up a slot: each of its candidates
        # is its matching's pair or searched by at most c UAVs.
        for i in range(n):
            if j not in got[i]:
                assert all(q == mine.get(i) or cover[q] <= c for q in got[i]), (j, i)
    old_cover = np.bincount(old.ravel(), minlength=m)
    if old_cover.min() >= c:
        np.testing.assert_array_equal(got, old)  # nothing to cover: the K nearest as before
    assert cover.min() >= min(c, old_cover.min())  # never worse for any mission point


def test_an_outlying_mission_point_is_searched_by_its_nearest_uavs():
    # Six UAVs on a line, five mission points near them and one far past the last UAV: the
    # far one is among nobody's 4 nearest; the matching gives it to one UAV, and the next
    # nearest two take it too (each gives up its farthest candidate that others search).
    u = np.c_[np.arange(6.0) * 2, np.zeros(6), np.zeros(6)]
    t = np.array([[1.0, 3, 0], [3, 3, 0], [5, 3, 0], [7, 3, 0], [9, 3, 0], [100, 0, 0]])
    before = candidate_pairs(u, t, 4, column_uavs=0)
    after = candidate_pairs(u, t, 4)
    assert int(np.sum(before == 5)) == 1
    assert sorted(np.nonzero((after == 5).any(axis=1))[0].tolist()) == [3, 4, 5]  # the nearest 3
    assert np.bincount(after.ravel(), minlength=6).min() >= 3


def test_candidate_ties_go_to_the_lower_index():
    # UAV 1 is equally far from both mission points; the matching still needs 1 -> 1.
    u = np.array([[10.0, 10, 0], [40, 10, 5], [40, 11, 5]])
    t = np.array([[20.0, 90, 6], [60, 90, 6], [40, 90, 6]])
    assert candidate_pairs(u[:2], t[:2], 1).tolist() == [[0], [1]]
    # Without the matching's say (K = 2 of 3): the tie at UAV 1 keeps index 0 before 1.
    d1 = np.linalg.norm(t - u[1], axis=1)
    assert d1[0] == d1[1]
    assert d1[2] < d1[0]
    assert candidate_pairs(u[1:2], t, 2).tolist() == [[0, 2]]


def test_setting_resolution():
    assert candidates_per_uav("auto", AUTO_ALL_UP_TO) is None
    assert AUTO_K < AUTO_ALL_UP_TO + 1
    assert candidates_per_uav("auto", AUTO_ALL_UP_TO + 1) == AUTO_K
    assert candidates_per_uav("all", 40) is None
    assert candidates_per_uav(40, 40) is None  # K = M: every pair
    assert candidates_per_uav(3, 40) == 3
    for bad in (0, 41, "some", 2.5, True):
        with pytest.raises(ValueError, match="pair_candidates"):
            candidates_per_uav(bad, 40)


def _tiny(**planner):
    data = tomllib.loads(TINY.format(range0=500))
    data["planner"].update(planner)
    return Scenario.from_dict(data)


@pytest.mark.parametrize("value, message", [
    ("some", "expected 'auto', 'all' or an integer"),
    (0, "must be >= 1"),
    (-2, "must be >= 1"),
    (True, "expected 'auto', 'all' or an integer"),
    (1.5, "expected 'auto', 'all' or an integer"),
    ([2], "expected 'auto', 'all' or an integer"),
    (3, "must be <= the 2 mission points"),
])
def test_bad_settings_raise_named_errors(value, message):
    with pytest.raises(ScenarioError) as e:
        _tiny(pair_candidates=value)
    assert "planner.pair_candidates" in str(e.value) and message in str(e.value)


def test_auto_searches_every_pair_up_to_16_mission_points():
    s = _tiny()
    assert s.planner.pair_candidates == "auto"
    assert PairsProblem.from_scenario(s).candidates is None
    assert PairsProblem.from_scenario(_tiny(pair_candidates=2)).candidates is None  # K = M
    assert PairsProblem.from_scenario(_tiny(pair_candidates="all")).candidates is None
    # 17 mission points: auto searches K per UAV.
    data = tomllib.loads(TINY.format(range0=500))
    n = AUTO_ALL_UP_TO + 1  # N = M (Eq. 12)
    data["uav"] = [dict(data["uav"][1], start=[5.0 * i + 5, 10, 5]) for i in range(n)]
    data["target"] = [{"position": [5.0 * j + 5, 90, 6]} for j in range(n)]
    big = PairsProblem.from_scenario(Scenario.from_dict(data))
    assert big.candidates.shape == (n, AUTO_K) and big.n_searched == n * AUTO_K


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(la, lb))


def test_every_pair_as_candidates_is_the_all_pairs_search_bit_for_bit():
    """The machinery (gather, keys, growth stages among the candidates, scatter) on a DE-free
    solver (cheap to compile; the DE is the same vmapped program either way)."""
    from test_growth import _BestOfSample

    s = _tiny()
    solver = _BestOfSample()
    prob = PairsProblem.from_scenario(s, domain_growth=True)
    ref = solve_pairs(prob, solver, key=jr.key(4), generations=1)
    full = jnp.tile(jnp.arange(2, dtype=jnp.int32), (2, 1))
    via = eqx.tree_at(lambda p: p.candidates, prob, full, is_leaf=lambda x: x is None)
    assert _leaves_equal(ref, solve_pairs(via, solver, key=jr.key(4), generations=1))
    # One candidate per UAV: each searched pair whose path is from its own domain (rung 0) is
    # its all-pairs result exactly (same domain, same key), the others placeholders.
    one = PairsProblem.from_scenario(_tiny(pair_candidates=1), domain_growth=True)
    sub = solve_pairs(one, solver, key=jr.key(4), generations=1)
    mask = np.asarray(sub.searched)
    assert mask.tolist() == [[True, False], [False, True]]
    own = mask & (np.asarray(sub.rung) == 0) & (np.asarray(ref.rung) == 0)
    assert own.any()
    for f in ("genes", "fitness", "length", "feasible", "trajectory", "control_points",
              "history"):
        np.testing.assert_array_equal(np.asarray(getattr(sub, f))[own],
                                      np.asarray(getattr(ref, f))[own], err_msg=f)
    # The gradient polish leaves a pair not searched alone (a polished placeholder might pass
    # the checks): never accepted, its placeholder route unchanged.
    from fdsjax import polish

    new, info = polish(one, sub, steps=4)
    assert not np.asarray(info.accepted)[~mask].any()
    for f in ("trajectory", "control_points", "length", "feasible"):
        np.testing.assert_array_equal(np.asarray(getattr(new, f))[~mask],
                                      np.asarray(getattr(sub, f))[~mask], err_msg=f)


def test_pairs_not_searched_are_never_feasible_nor_chosen():
    from test_growth import _BestOfSample

    s = _tiny(pair_candidates=1, gradient_polish=False)
    r = plan(s, solver=_BestOfSample(), generations=1)
    p = r.pairs
    mask = np.asarray(p.searched)
    assert mask.tolist() == [[True, False], [False, True]]
    # Placeholders: finite straight lines, marked, never feasible (check_pairs keeps them so).
    for name in ("trajectory", "control_points", "key_points", "genes", "length", "fitness",
                 "time_h", "history"):
        assert np.isfinite(np.asarray(getattr(p, name))).all(), name
    assert not np.asarray(p.feasible)[~mask].any()
    assert (np.asarray(p.rung)[~mask] == -1).all()
    traj = np.asarray(p.trajectory)[0, 1]
    start, goal = np.array(s.uavs[0].start), np.array(s.targets[1].position)
    np.testing.assert_allclose(traj[0], start, atol=1e-4)
    np.testing.assert_allclose(traj[-1], goal, atol=1e-4)
    np.testing.assert_allclose(float(p.length[0, 1]), np.linalg.norm(goal - start), rtol=1e-5)
    # check_pairs does not re-judge a placeholder (a straight line may well pass the checks).
    forced = eqx.tree_at(lambda q: q.feasible, p, jnp.ones_like(p.feasible))
    assert np.asarray(check_pairs(s, forced).feasible)[~mask].sum() == 0
    # It measures the pairs searched only, with the verdicts of measuring every pair.
    every = eqx.tree_at(lambda q: q.searched, p, None)
    np.testing.assert_array_equal(np.asarray(check_pairs(s, every).feasible)[mask],
                                  np.asarray(p.feasible)[mask])
    # No method's assignment uses a pair not searched.
    for m, res in r.methods["methods"].items():
        perm = np.asarray(res.perm)
        assert mask[np.arange(2), perm].all(), m
    d = json.loads(json.dumps(plan_document(r, s)))
    assert check_plan_document(d) == []
    assert d["feasible"] and d["assignment"] == [0, 1]
    assert d["pairs"]["n_searched"] == 2 and d["pairs"]["candidates_per_uav"] == 1
    assert d["pairs"]["searched"] == mask.tolist() and d["planner"]["pair_candidates"] == 1
    assert d["pairs"]["fitness"][0][1] is None and d["pairs"]["fitness"][1][0] is None
    # The contract refuses a pair feasible but not searched.
    d["pairs"]["feasible"][0][1] = True
    assert any("not searched" in e for e in check_plan_document(d))
    # A plan that flies a pair not searched is infeasible, whatever its placeholder's route
    # checks say (its UAV takes no part in separation): an "assignment" violation.
    off = jnp.asarray([[False, False], [False, True]])
    forged = eqx.tree_at(lambda q: (q.pairs.searched, q.pairs.feasible), r,
                         (off, p.feasible & off))
    v = [x for x in plan_violations(forged, s) if x["constraint"] == "assignment"]
    assert [(x["uav"], x["target"]) for x in v] == [(0, 0)]
    dd = json.loads(json.dumps(plan_document(forged, s)))
    assert not dd["feasible"] and check_plan_document(dd) == []


SHARD_SNIPPET = """
import json, tomllib
import equinox as eqx, jax, jax.random as jr, numpy as np
import sys; sys.path.insert(0, "tests")
from test_cli import TINY
from test_growth import _BestOfSample
from fdsjax import PairsProblem, Scenario, solve_pairs
from fdsjax._shard import device_mesh, solve_pairs_sharded
data = tomllib.loads(TINY.format(range0=500))
data["planner"]["pair_candidates"] = 1
prob = PairsProblem.from_scenario(Scenario.from_dict(data))
solver = _BestOfSample()
ref = solve_pairs(prob, solver, key=jr.key(2), generations=1)
sh = solve_pairs_sharded(prob, solver, key=jr.key(2), generations=1, mesh=device_mesh())
exact = ("genes", "fitness", "feasible", "length", "trajectory", "control_points", "searched",
         "rung", "history")
# (the split runs on both devices; its result is assembled on the first)
print(json.dumps({"devices": device_mesh().devices.size,
                  "differ": [f for f in exact if not np.array_equal(getattr(ref, f), getattr(sh, f))],
                  # the device-side report's float32 values may round apart (another fusion)
                  "close": all(np.allclose(a, b, rtol=1e-6, atol=1e-5) for a, b in zip(
                      jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(sh)))}))
"""


@pytest.mark.slow
def test_candidate_search_split_over_2_cpu_devices_equals_one_device():
    # The users' compile options (not the suite's FDSJAX_XLA_OPT_LEVEL, tests/conftest.py):
    # the bit-for-bit equality of the split and the unsplit program is the users'.
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), FDSJAX_XLA_OPT_LEVEL="")
    p = subprocess.run([sys.executable, "-c", SHARD_SNIPPET], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got == {"devices": 2, "differ": [], "close": True}, got


def test_bench_plan_rows_say_which_pairs_were_searched():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench

    st = {"median": 1.0, "min": 1.0, "max": 1.0, "n": 1}
    case = dict(uavs=32, compile_s=st, run_s=st, warm_wall_s=st, feasible=True, total=875.9,
                chosen="de_local_search", gap_to_lower_bound=0.01, pair_candidates="auto")
    res = {"cases": {"plan_row32": dict(case, candidates_per_uav=12, pairs_searched=384),
                     "plan_row16": dict(case, uavs=16, candidates_per_uav=None)}}
    md = bench.table(res)
    assert "pairs: 12 of 32 per UAV (384 searched)" in md and "; all pairs" in md
    with pytest.raises(SystemExit):
        bench.main(["--pair-candidates", "0", "--cases"])


def test_assignment_routes_are_the_pairs_searched():
    """`assign_problem`'s ``routes``: each UAV's searched mission points (None with every pair);
    a row with fewer is padded with its lowest unsearched ones (counted in separation)."""
    from fdsjax._plan import _routes

    assert _routes(None) is None
    assert _routes(np.ones((3, 3), bool)) is None
    s = np.array([[True, False, True], [False, True, False], [True, True, False]])
    np.testing.assert_array_equal(_routes(s), [[0, 2], [0, 1], [0, 1]])
    s = np.array([[False, True, False, True], [True, False, True, False],
                  [False, False, True, True], [True, True, False, False]])
    r = _routes(s)
    assert r.dtype == np.int32
    np.testing.assert_array_equal(r, [[1, 3], [0, 2], [2, 3], [0, 1]])
