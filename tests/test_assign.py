"""The cooperative assignment (Section 3.2, Eq. 11-24) against independent references.

References: a float64 numpy/pure-Python version of the documented rules (loops; the timing
rule in topological order rather than by Jacobi passes), an exact closest-approach
computation for the separation (merged sample times, no grid), brute-force enumeration with
itertools, and scipy's linear programming for the optimality of the timing rule.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment, linprog

from fdsjax import _xla
from fdsjax._assign import (
    UAV_CONSTRAINTS,
    AssignProblem,
    code_bounds,
    evaluate_assignment,
    exact_assignment,
    list_violations,
    schedule,
    solve_assignment,
)
from fdsjax._coding import codes_from_permutation, correct_permutation
from fdsjax._de import ADEA

# --------------------------------------------------------------------------- instances


def polyline_problem(starts, targets, *, mids=None, samples=9, **kw) -> dict:
    """Arrays of an AssignProblem whose pair (i, j) flies start_i -> [mid_ij ->] target_j.

    Each path is a polyline through its corner points, sampled at ``samples`` points evenly
    in arc length per leg; length = its exact arc length. Returns a dict of numpy float64
    arrays (and whatever is in ``kw``), ready for ``AssignProblem(**d)``.
    """
    starts, targets = np.asarray(starts, float), np.asarray(targets, float)
    n, m = len(starts), len(targets)
    traj = np.zeros((n, m, samples, 3))
    for i in range(n):
        for j in range(m):
            corners = [starts[i]] + ([] if mids is None else [mids[i][j]]) + [targets[j]]
            corners = np.asarray(corners, float)
            legs = len(corners) - 1
            # samples points: corners included, the rest spread over the legs.
            u = np.linspace(0, legs, samples)
            k = np.minimum(u.astype(int), legs - 1)
            f = (u - k)[:, None]
            traj[i, j] = corners[k] * (1 - f) + corners[k + 1] * f
    seg = np.linalg.norm(np.diff(traj, axis=2), axis=-1)
    arclen = np.concatenate([np.zeros((n, m, 1)), np.cumsum(seg, axis=2)], axis=2)
    d = dict(length=arclen[..., -1], path_ok=np.ones((n, m), bool), traj=traj, arclen=arclen)
    ones = np.ones(n)
    d.update(
        vmin=30 * ones,
        vmax=50 * ones,
        wmin=0 * ones,
        wmax=0 * ones,
        max_range=1e4 * ones,
        max_time=1e3 * ones,
        capacity=ones,
        need=np.ones(m),
        order=np.zeros((0, 2), int),
        min_sep=0.0,
        mu=1.0,
        lam=1.0,
        tau=1.0,
        violation=1000.0,
        order_margin=1e-3,
        n_time=64,
    )
    d.update(kw)
    return d


def random_problem(seed: int, n: int, *, bent=True, n_order=2, n_time=48, samples=9) -> dict:
    """A random instance where every kind of violation can occur for some assignment."""
    rng = np.random.default_rng(seed)
    starts = np.c_[rng.uniform(0, 100, (n, 2)), rng.uniform(10, 20, n)]
    targets = np.c_[rng.uniform(0, 100, (n, 2)), rng.uniform(0, 5, n)]
    mids = None
    if bent:
        offset = np.concatenate([rng.normal(0, 10, (n, n, 2)), rng.normal(0, 2, (n, n, 1))], -1)
        mids = (starts[:, None] + targets[None]) / 2 + offset
    vmin = rng.uniform(20, 40, n)
    wmin = rng.uniform(0, 1, n)
    perm = rng.permutation(n)  # a random topological order of the mission points
    pairs = set()
    while len(pairs) < min(n_order, n * (n - 1) // 2):
        a, b = sorted(rng.choice(n, 2, replace=False))
        pairs.add((int(perm[a]), int(perm[b])))
    return polyline_problem(
        starts,
        targets,
        mids=mids,
        samples=samples,
        path_ok=rng.random((n, n)) > 0.15,
        vmin=vmin,
        vmax=vmin + rng.uniform(5, 30, n),
        wmin=wmin,
        wmax=wmin + rng.uniform(0, 1.5, n),
        max_range=rng.uniform(50, 130, n),
        max_time=rng.uniform(1.2, 4.0, n),
        capacity=rng.choice([1.0, 2.0], n),
        need=rng.choice([1.0, 2.0], n, p=[0.7, 0.3]),
        order=np.array(sorted(pairs), int).reshape(-1, 2),
        min_sep=rng.uniform(2, 6),
        n_time=n_time,
    )


# --------------------------------------------------------------------------- float64 reference


def ref_schedule(d: dict, perm) -> dict:
    """The documented timing rule, in float64, processing mission points in topological order."""
    n = len(perm)
    dist = np.array([d["length"][i, perm[i]] for i in range(n)])
    t_fast = dist / d["vmax"]
    t_cap = np.maximum(t_fast, np.minimum(dist / d["vmin"], d["max_time"]))
    early, late = d["wmin"] + t_fast, d["wmax"] + t_cap
    owner = {int(perm[i]): i for i in range(n)}
    arr = early.copy()
    preds = {j: [int(a) for a, b in d["order"] if b == j] for j in range(n)}
    done: set[int] = set()
    for _ in range(n):  # Kahn: a mission point is final once all its predecessors are
        for j in range(n):
            if j in done or any(a not in done for a in preds[j]):
                continue
            u = owner[j]
            for a in preds[j]:
                want = arr[owner[a]] + d["order_margin"]
                if want <= late[u]:
                    arr[u] = max(arr[u], want)
            done.add(j)
    delay = arr - early
    wait = d["wmin"] + np.minimum(delay, d["wmax"] - d["wmin"])
    t = t_fast + delay - (wait - d["wmin"])
    speed = np.where(
        dist > 0, np.clip(dist / np.where(t > 0, t, 1), d["vmin"], d["vmax"]), d["vmax"]
    )
    flight = np.where(dist > 0, dist / speed, 0.0)
    return dict(speed=speed, wait=wait, flight=flight, arrival=wait + flight, dist=dist)


def ref_positions(d: dict, perm, sched: dict, times) -> np.ndarray:
    """[T, N, 3] positions at the given instants (clamped to start/end), np.interp per axis."""
    n = len(perm)
    out = np.zeros((len(times), n, 3))
    for i in range(n):
        arc, pts = d["arclen"][i, perm[i]], d["traj"][i, perm[i]]
        ft = sched["flight"][i]
        frac = np.clip((times - sched["wait"][i]) / ft, 0, 1) if ft > 0 else np.ones(len(times))
        for c in range(3):
            out[:, i, c] = np.interp(frac * arc[-1], arc, pts[:, c])
    return out


def ref_lattice(d: dict, sched: dict) -> np.ndarray:
    """The documented lattice: n_time instants from min wmin to the latest possible arrival."""
    dist = np.asarray(d["length"], float)
    t_cap = np.maximum(dist / d["vmax"][:, None],
                       np.minimum(dist / d["vmin"][:, None], d["max_time"][:, None]))
    lo = min(d["wmin"].min(), sched["wait"].min())
    hi = max((d["wmax"] + t_cap.max(axis=1)).max(), sched["arrival"].max())
    return np.linspace(lo, hi, d["n_time"])


def ref_separation_grid(d: dict, perm, sched: dict) -> np.ndarray:
    """[N, N] closest approach by the documented rule: each pair on the lattice instants
    inside the interval when both are airborne plus that interval's ends, linear between."""
    n = len(perm)
    w, arr = sched["wait"], sched["arrival"]
    lattice = ref_lattice(d, sched)
    out = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            lo, hi = max(w[i], w[j]), min(arr[i], arr[j])
            if lo > hi:
                continue
            grid = np.r_[lo, lattice[(lattice > lo) & (lattice < hi)], hi]
            pos = ref_positions(d, perm, sched, grid)
            best = float(np.linalg.norm(pos[0, i] - pos[0, j]))
            for k in range(len(grid) - 1):
                r0 = pos[k, i] - pos[k, j]
                dr = (pos[k + 1, i] - pos[k + 1, j]) - r0
                s = 0.0 if dr @ dr == 0 else min(max(-(r0 @ dr) / (dr @ dr), 0.0), 1.0)
                best = min(best, float(np.linalg.norm(r0 + s * dr)))
            out[i, j] = out[j, i] = best
    return out


def exact_separation(d: dict, perm, sched: dict, i: int, j: int) -> float:
    """Exact closest approach of UAVs i, j flying their polylines at constant speed (no grid)."""

    def times(u):
        arc = d["arclen"][u, perm[u]]
        return sched["wait"][u] + arc / arc[-1] * sched["flight"][u], d["traj"][u, perm[u]]

    (ti, pi), (tj, pj) = times(i), times(j)
    lo, hi = max(ti[0], tj[0]), min(ti[-1], tj[-1])
    if lo > hi:
        return math.inf
    ts = np.unique(np.r_[ti, tj, lo, hi])
    ts = ts[(ts >= lo) & (ts <= hi)]

    def at(t, tt, pp):
        return np.stack([np.interp(t, tt, pp[:, c]) for c in range(3)], -1)

    r = at(ts, ti, pi) - at(ts, tj, pj)
    best = float(np.linalg.norm(r[0]))  # also the answer when they overlap for an instant
    for k in range(len(ts) - 1):
        r0, dr = r[k], r[k + 1] - r[k]
        s = 0.0 if dr @ dr == 0 else min(max(-(r0 @ dr) / (dr @ dr), 0.0), 1.0)
        best = min(best, float(np.linalg.norm(r0 + s * dr)))
    return best


def ref_evaluate(d: dict, perm, sep=None) -> dict:
    """Eq. (11) and every violation, float64, loops."""
    perm = [int(x) for x in perm]
    n = len(perm)
    s = ref_schedule(d, perm)
    v = {name: [False] * n for name in UAV_CONSTRAINTS}
    for i in range(n):
        j = perm[i]
        v["max_range"][i] = s["dist"][i] > d["max_range"][i]
        v["speed"][i] = not (d["vmin"][i] <= s["speed"][i] <= d["vmax"][i])
        v["max_time"][i] = s["flight"][i] > d["max_time"][i]
        v["payload"][i] = d["need"][j] > d["capacity"][i]
        v["wait"][i] = not (d["wmin"][i] <= s["wait"][i] <= d["wmax"][i])
        v["path"][i] = not d["path_ok"][i, j]
    owner = {perm[i]: i for i in range(n)}
    order = [bool(s["arrival"][owner[a]] >= s["arrival"][owner[b]]) for a, b in d["order"]]
    sep = ref_separation_grid(d, perm, s) if sep is None else sep
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if sep[i, j] < d["min_sep"]]
    count = sum(map(sum, v.values())) + sum(order) + len(pairs)
    total = (
        d["mu"] * s["dist"].sum() + d["lam"] * s["flight"].max() + d["tau"] * d["violation"] * count
    )
    return dict(s, violated=v, order=order, pairs=pairs, count=count, total=total, sep=sep)


def brute_force(d: dict) -> tuple[float, tuple]:
    """The smallest reference total over all permutations (itertools)."""
    n = len(d["vmin"])
    best = min((ref_evaluate(d, p)["total"], p) for p in itertools.permutations(range(n)))
    return best


def problem(d: dict) -> AssignProblem:
    return AssignProblem(**d)


# --------------------------------------------------------------------------- evaluate vs reference


@pytest.mark.parametrize("seed,n", [(0, 3), (1, 4), (2, 5), (3, 5), (4, 4)])
def test_evaluate_matches_float64_reference(seed, n):
    d = random_problem(seed, n, n_order=3)
    p = problem(d)
    rng = np.random.default_rng(100 + seed)
    for perm in [np.arange(n)] + [rng.permutation(n) for _ in range(3)]:
        r = evaluate_assignment(p, jnp.asarray(perm))
        ref = ref_evaluate(d, perm)
        np.testing.assert_allclose(r.speed, ref["speed"], rtol=1e-5)
        np.testing.assert_allclose(r.wait, ref["wait"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(r.flight_time, ref["flight"], rtol=1e-5)
        np.testing.assert_allclose(r.arrival, ref["arrival"], rtol=1e-5)
        for k, name in enumerate(UAV_CONSTRAINTS):
            assert r.violations.uav_violated[k].tolist() == ref["violated"][name], name
        assert r.violations.order_violated.tolist() == ref["order"]
        got_pairs = [
            (i, j) for i in range(n) for j in range(i + 1, n) if r.violations.pair_violated[i, j]
        ]
        assert got_pairs == ref["pairs"]
        pd = np.asarray(r.violations.pair_distance)
        finite = np.isfinite(ref["sep"])
        assert np.array_equal(np.isfinite(pd), finite)
        np.testing.assert_allclose(pd[finite], ref["sep"][finite], rtol=1e-4, atol=1e-3)
        assert int(r.n_violations) == ref["count"]
        np.testing.assert_allclose(r.total, ref["total"], rtol=1e-5)
        np.testing.assert_allclose(r.distance, ref["dist"].sum(), rtol=1e-5)
        np.testing.assert_allclose(r.time, ref["flight"].max(), rtol=1e-5)
        np.testing.assert_allclose(r.penalty, 1000.0 * ref["count"], rtol=1e-6)
        want_min = ref["sep"].min()
        assert (np.isinf(want_min) and np.isinf(r.min_separation)) or np.isclose(
            r.min_separation, want_min, rtol=1e-4, atol=1e-3
        )


def test_random_instances_exercise_every_violation():
    """The instances above are not vacuous: over a few of them, each constraint is broken."""
    seen = {name: 0 for name in UAV_CONSTRAINTS + ("order", "separation")}
    for seed in range(6):
        d = random_problem(seed, 5, n_order=3)
        for perm in itertools.islice(itertools.permutations(range(5)), 0, 120, 7):
            ref = ref_evaluate(d, perm)
            for name in UAV_CONSTRAINTS:
                seen[name] += sum(ref["violated"][name])
            seen["order"] += sum(ref["order"])
            seen["separation"] += len(ref["pairs"])
    assert seen.pop("speed") == 0 and seen.pop("wait") == 0  # the rule keeps these
    assert all(c > 0 for c in seen.values()), seen


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_separation_exact_on_straight_paths(seed):
    """On straight paths flown at constant speed the interval rule is exact (no grid error)."""
    d = random_problem(seed, 5, bent=False, n_time=8, n_order=3)
    p = problem(d)
    perm = np.random.default_rng(seed).permutation(5)
    r = evaluate_assignment(p, jnp.asarray(perm))
    sched = ref_schedule(d, perm)
    for i in range(5):
        for j in range(i + 1, 5):
            want = exact_separation(d, perm, sched, i, j)
            got = float(r.violations.pair_distance[i, j])
            if math.isinf(want):
                assert math.isinf(got)
            else:
                assert got == pytest.approx(want, rel=1e-4, abs=2e-3)


def test_separation_bent_paths_close_to_exact():
    """On bent paths the grid rule approaches the exact closest approach as n_time grows."""
    d = random_problem(7, 5, bent=True, n_order=0)
    perm = np.arange(5)
    sched = ref_schedule(d, perm)
    exact = np.array(
        [
            [exact_separation(d, perm, sched, i, j) if i != j else np.inf for j in range(5)]
            for i in range(5)
        ]
    )
    finite = np.isfinite(exact)
    errs = []
    for n_time in (8, 512):
        r = evaluate_assignment(problem(dict(d, n_time=n_time)), jnp.asarray(perm))
        got = np.asarray(r.violations.pair_distance)
        assert np.array_equal(np.isfinite(got), finite)
        errs.append(np.max(np.abs(got[finite] - exact[finite])))
    assert errs[-1] < 0.05 and errs[-1] <= errs[0]


@pytest.mark.parametrize("seed", [7, 3])
def test_separation_bound_below_exact(seed):
    """``sep_bound``: on bent paths and a coarse lattice, every pair's distance is at most
    the exact closest approach (float64, merged sample times) and within the deviations of
    it, where the linear rule overshoots it (the dip a turn makes inside an interval)."""
    d = random_problem(seed, 6, bent=True, n_order=2, n_time=10)
    rng = np.random.default_rng(seed)
    over, slack = 0.0, []
    for perm in [rng.permutation(6) for _ in range(4)]:
        sched = ref_schedule(d, perm)
        exact = np.array([[exact_separation(d, perm, sched, i, j) if i != j else np.inf
                           for j in range(6)] for i in range(6)])
        fin = np.isfinite(exact)
        lin = np.asarray(evaluate_assignment(problem(d), jnp.asarray(perm))
                         .violations.pair_distance)
        got = np.asarray(evaluate_assignment(problem(dict(d, sep_bound=True)), jnp.asarray(perm))
                         .violations.pair_distance)
        assert np.array_equal(np.isfinite(got), fin)
        assert np.all(got[fin] <= exact[fin] + 1e-4 * (1 + exact[fin]))
        over = max(over, float(np.max(lin[fin] - exact[fin])))
        fine = np.asarray(evaluate_assignment(problem(dict(d, sep_bound=True, n_time=1000)),
                                              jnp.asarray(perm)).violations.pair_distance)
        assert np.all(fine[fin] <= exact[fin] + 1e-4 * (1 + exact[fin]))
        slack.append(np.max(exact[fin] - fine[fin]))
    assert over > 0.05  # the linear rule misses a dip: the bound is needed here
    assert max(slack) < 0.3  # and it closes in on the exact value (paths ~100 long)


def test_separation_analytic_crossing():
    """Two UAVs crossing at the same time: distance 0 at the crossing, at t = 50.25 / 50 h."""
    d = polyline_problem(
        [[0, 0, 0], [0, 10, 0]], [[100, 10, 0], [100, 0, 0]], min_sep=5.0, n_time=7
    )
    r = evaluate_assignment(problem(d), jnp.array([0, 1]))
    assert float(r.violations.pair_distance[0, 1]) == pytest.approx(0.0, abs=1e-3)
    assert float(r.violations.pair_time[0, 1]) == pytest.approx(np.hypot(50, 5) / 50, rel=1e-5)
    assert bool(r.violations.pair_violated[0, 1]) and bool(r.violations.pair_violated[1, 0])
    assert float(r.min_separation) == pytest.approx(0.0, abs=1e-3)
    assert int(r.n_violations) == 1  # one per pair, not per close instant


def test_separation_ground_and_after_strike_do_not_count():
    # UAV 1 sits at (50, 0) until t = 2.5 h; UAV 0 flies through (50, 0) at t = 1 h and
    # strikes (100, 0) at t = 2 h.
    d = polyline_problem(
        [[0, 0, 0], [50, 0, 0]],
        [[100, 0, 0], [50, 100, 0]],
        min_sep=5.0,
        vmin=np.array([50.0, 50.0]),
        wmin=np.array([0.0, 2.5]),
        wmax=np.array([0.0, 2.5]),
    )
    r = evaluate_assignment(problem(d), jnp.array([0, 1]))
    assert not bool(r.violations.pair_violated[0, 1])
    assert np.isinf(float(r.min_separation))  # never both airborne
    # Departing at the very instant of the other's strike: both airborne at that instant.
    d["wmin"] = d["wmax"] = np.array([0.0, 2.0])
    r = evaluate_assignment(problem(d), jnp.array([0, 1]))
    assert float(r.min_separation) == pytest.approx(50.0)
    assert float(r.violations.pair_time[0, 1]) == pytest.approx(2.0)
    # UAV 0 strikes (50, 0) at t = 1 h; UAV 1 departs from (50, -1) at t = 1.5 h.
    d = polyline_problem(
        [[0, 0, 0], [50, -1, 0]],
        [[50, 0, 0], [50, 100, 0]],
        min_sep=5.0,
        vmin=np.array([50.0, 50.0]),
        wmin=np.array([0.0, 1.5]),
        wmax=np.array([0.0, 1.5]),
    )
    r = evaluate_assignment(problem(d), jnp.array([0, 1]))
    assert not bool(r.violations.pair_violated[0, 1])
    # Same, but UAV 1 departs at t = 0.9 h while UAV 0 is 5 km out: a conflict.
    d["wmin"] = d["wmax"] = np.array([0.0, 0.9])
    r = evaluate_assignment(problem(d), jnp.array([0, 1]))
    assert bool(r.violations.pair_violated[0, 1])
    assert float(r.min_separation) < 5.0


# --------------------------------------------------------------------------- one constraint each


def two_by_two(**kw) -> dict:
    """UAVs at (0,0) and (0,50); targets at (100,0) and (100,50): identity is the short one."""
    return polyline_problem([[0, 0, 0], [0, 50, 0]], [[100, 0, 0], [100, 50, 0]], **kw)


def names(p, r):
    return [(v["constraint"], v["uav"]) for v in list_violations(p, r)]


def test_no_constraint_identity_is_optimal():
    d = two_by_two()
    p = problem(d)
    best = exact_assignment(p)
    assert best.perm.tolist() == [0, 1] and int(best.n_violations) == 0
    np.testing.assert_allclose(best.total, 200 + 100 / 50, rtol=1e-6)


def test_c1_max_range():
    d = two_by_two(max_range=np.array([99.0, 1e4]))
    p = problem(d)
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert names(p, r) == [("max_range", 0)]
    (v,) = list_violations(p, r)
    assert v["target"] == 0 and v["value"] == pytest.approx(100) and v["limit"] == 99
    # UAV 0's path to target 1 is short, UAV 1's to target 0 long: identity is best ...
    length = np.array([[100.0, 95.0], [120.0, 100.0]])
    assert exact_assignment(problem(two_by_two(length=length))).perm.tolist() == [0, 1]
    # ... unless UAV 0's range is below 100.
    best = exact_assignment(problem(two_by_two(length=length, max_range=np.array([99.0, 1e4]))))
    assert best.perm.tolist() == [1, 0] and int(best.n_violations) == 0


def test_c2_speed_and_c6_wait_with_an_explicit_timing():
    d = two_by_two(wmax=np.array([1.0, 1.0]))
    p = problem(d)
    r = evaluate_assignment(
        p, jnp.array([0, 1]), speed=jnp.array([60.0, 40.0]), wait=jnp.array([0.5, 0.0])
    )
    assert names(p, r) == [("speed", 0)]
    assert list_violations(p, r)[0]["limit"] == 50
    r = evaluate_assignment(
        p, jnp.array([0, 1]), speed=jnp.array([25.0, 40.0]), wait=jnp.array([0.5, 0.0])
    )
    assert names(p, r) == [("speed", 0)] and list_violations(p, r)[0]["limit"] == 30
    r = evaluate_assignment(
        p, jnp.array([0, 1]), speed=jnp.array([40.0, 40.0]), wait=jnp.array([1.5, -0.1])
    )
    assert names(p, r) == [("wait", 0), ("wait", 1)]
    assert [v["limit"] for v in list_violations(p, r)] == [1.0, 0.0]
    # The timing rule's own speeds and waits never break C2 / C6.
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert int(r.n_violations) == 0
    np.testing.assert_allclose(r.speed, [50, 50])
    np.testing.assert_allclose(r.wait, [0, 0])


def test_c3_max_time():
    d = two_by_two(max_time=np.array([1.9, 1e3]))  # 100 km at 50 km/h: 2 h
    p = problem(d)
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert names(p, r) == [("max_time", 0)]
    v = list_violations(p, r)[0]
    assert v["value"] == pytest.approx(2.0) and v["limit"] == pytest.approx(1.9)
    length = np.array([[100.0, 90.0], [115.0, 100.0]])
    assert exact_assignment(problem(two_by_two(length=length))).perm.tolist() == [0, 1]
    best = exact_assignment(problem(two_by_two(length=length, max_time=np.array([1.9, 1e3]))))
    assert best.perm.tolist() == [1, 0] and int(best.n_violations) == 0


def test_c4_payload():
    d = two_by_two(capacity=np.array([1.0, 2.0]), need=np.array([2.0, 1.0]))
    p = problem(d)
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert names(p, r) == [("payload", 0)]
    v = list_violations(p, r)[0]
    assert v["value"] == 2 and v["limit"] == 1 and v["target"] == 0
    best = exact_assignment(p)
    assert best.perm.tolist() == [1, 0] and int(best.n_violations) == 0


def test_c5_order_makes_the_later_uav_wait_then_slow_down():
    # Target 1 (UAV 1, 50 km, 1 h) must come after target 0 (UAV 0, 100 km, 2 h).
    base = polyline_problem(
        [[0, 0, 0], [50, 50, 0]],
        [[100, 0, 0], [100, 50, 0]],
        vmin=np.array([10.0, 10.0]),
        order=np.array([[0, 1]]),
    )
    p = problem(dict(base, wmax=np.array([0.0, 5.0])))
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert int(r.n_violations) == 0
    np.testing.assert_allclose(r.wait, [0.0, 1.0 + 1e-3], rtol=1e-5)  # waits, full speed
    np.testing.assert_allclose(r.speed, [50.0, 50.0])
    assert float(r.arrival[1]) > float(r.arrival[0])
    # Without wait it slows down: 50 km in 2.001 h.
    p = problem(dict(base, wmax=np.array([0.0, 0.5])))
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert int(r.n_violations) == 0
    np.testing.assert_allclose(r.wait, [0.0, 0.5])
    np.testing.assert_allclose(r.flight_time[1], 2.0 + 1e-3 - 0.5, rtol=1e-5)
    np.testing.assert_allclose(r.speed[1], 50 / 1.501, rtol=1e-5)
    # Neither can make it (vmin 40: at most 1.25 h): violated, and UAV 1 is not delayed.
    p = problem(dict(base, vmin=np.array([10.0, 40.0]), wmax=np.array([0.0, 0.5])))
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert names(p, r) == [("order", 1)]
    v = list_violations(p, r)[0]
    assert v["target"] == 1 and v["before_target"] == 0 and v["before_uav"] == 0
    assert v["value"] == pytest.approx(1.0) and v["limit"] == pytest.approx(2.0)
    np.testing.assert_allclose(r.wait, [0, 0])
    np.testing.assert_allclose(r.speed, [50, 50])
    # The flight-time limit caps the slowdown too (the rule never trades C5 for C3).
    p = problem(dict(base, max_time=np.array([1e3, 1.2]), wmax=np.array([0.0, 0.5])))
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert names(p, r) == [("order", 1)]


def test_c5_order_changes_the_assignment():
    # Identical UAVs; target 1 is nearer. Order (1 before 0) is met only if the UAV striking 1
    # is the fast one.
    d = polyline_problem(
        [[0, 0, 0], [0, 10, 0]],
        [[100, 0, 0], [60, 10, 0]],
        vmin=np.array([10.0, 70.0]),
        vmax=np.array([50.0, 80.0]),
    )
    free = exact_assignment(problem(d))
    ordered = exact_assignment(problem(dict(d, order=np.array([[0, 1]]))))
    assert int(free.n_violations) == 0 and int(ordered.n_violations) == 0
    assert free.perm.tolist() != ordered.perm.tolist()
    assert float(ordered.arrival[ordered.perm.tolist().index(0)]) < float(
        ordered.arrival[ordered.perm.tolist().index(1)]
    )


def test_c7_path_not_ok():
    d = two_by_two(path_ok=np.array([[False, True], [True, True]]))
    p = problem(d)
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert names(p, r) == [("path", 0)]
    best = exact_assignment(p)
    assert best.perm.tolist() == [1, 0] and int(best.n_violations) == 0


def test_c8_separation_changes_the_assignment():
    # Identity: straight paths that cross at the same time. Swap: longer detours, 10+ apart.
    starts, targets = [[0, 0, 0], [0, 10, 0]], [[100, 10, 0], [100, 0, 0]]
    mids = [[[50, 5, 0], [50, -20, 0]], [[50, 30, 0], [50, 5, 0]]]
    d = polyline_problem(starts, targets, mids=mids, min_sep=5.0)
    no_sep = exact_assignment(problem(dict(d, min_sep=0.0)))
    assert no_sep.perm.tolist() == [0, 1]
    p = problem(d)
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert names(p, r) == [("separation", 0)]
    v = list_violations(p, r)[0]
    assert v["other_uav"] == 1 and v["limit"] == 5.0 and v["value"] < 1e-3
    best = exact_assignment(p)
    assert best.perm.tolist() == [1, 0] and int(best.n_violations) == 0
    assert float(best.min_separation) == pytest.approx(10.0, rel=1e-5)


# --------------------------------------------------------------------------- timing rule


def lp_schedule(d: dict, perm):
    """scipy: least total arrival, and least max flight time, under all order pairs (or None)."""
    n = len(perm)
    dist = np.array([d["length"][i, perm[i]] for i in range(n)])
    t_fast = dist / d["vmax"]
    t_cap = np.maximum(t_fast, np.minimum(dist / d["vmin"], d["max_time"]))
    owner = {int(perm[i]): i for i in range(n)}
    # Variables: w (n), t (n), z. Order: (w_a + t_a) - (w_b + t_b) <= -margin.
    rows = []
    for a, b in d["order"]:
        row = np.zeros(2 * n + 1)
        ua, ub = owner[int(a)], owner[int(b)]
        row[ua] += 1
        row[n + ua] += 1
        row[ub] -= 1
        row[n + ub] -= 1
        rows.append(row)
    rhs = [-d["order_margin"]] * len(rows)
    for i in range(n):  # t_i - z <= 0
        row = np.zeros(2 * n + 1)
        row[n + i], row[-1] = 1, -1
        rows.append(row)
        rhs.append(0.0)
    bounds = (
        [(lo, hi) for lo, hi in zip(d["wmin"], d["wmax"])]
        + [(lo, hi) for lo, hi in zip(t_fast, t_cap)]
        + [(None, None)]
    )
    c_arr = np.r_[np.ones(2 * n), 0]
    res = linprog(c_arr, A_ub=np.array(rows), b_ub=rhs, bounds=bounds, method="highs")
    if res.status == 2:
        return None
    assert res.status == 0
    arrival = res.x[:n] + res.x[n : 2 * n]
    res2 = linprog(
        np.r_[np.zeros(2 * n), 1], A_ub=np.array(rows), b_ub=rhs, bounds=bounds, method="highs"
    )
    return arrival, res2.x[-1]


def test_timing_rule_meets_order_whenever_possible():
    """Random chains and DAGs: when an LP finds a timing meeting every order pair, the rule
    meets them all, with the LP's least arrivals and least max flight time (its optimality)."""
    sched_jit = jax.jit(schedule)
    feasible = infeasible = 0
    for seed in range(60):
        rng = np.random.default_rng(seed)
        n, n_order = [(3, 3), (5, 4), (6, 8)][seed % 3]  # three shapes: three compilations
        d = random_problem(1000 + seed, n, n_order=n_order)
        d["max_time"] = d["max_time"] * rng.choice([1.0, 100.0])
        perm = rng.permutation(n)
        p = problem(d)
        s = sched_jit(p, jnp.asarray(perm))
        # In the problem's own (float32) values: the windows are exact.
        assert np.all(s.speed >= p.vmin) and np.all(s.speed <= p.vmax)
        assert np.all(s.wait >= p.wmin) and np.all(s.wait <= p.wmax)
        lp = lp_schedule(d, perm)
        if lp is None:
            infeasible += 1
            continue
        feasible += 1
        owner = np.argsort(perm)
        arrival = np.asarray(s.arrival)
        for a, b in d["order"]:  # Eq. (21), strict
            assert arrival[owner[a]] < arrival[owner[b]], seed
        np.testing.assert_allclose(s.arrival, lp[0], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(jnp.max(s.flight_time), lp[1], rtol=1e-5, atol=1e-5)
    assert feasible >= 10 and infeasible >= 5, (feasible, infeasible)


def test_schedule_jit_vmap_matches_loop():
    d = random_problem(5, 5, n_order=3)
    p = problem(d)
    perms = jnp.asarray(np.array(list(itertools.permutations(range(5)))[::11]))
    batched = jax.jit(jax.vmap(evaluate_assignment, in_axes=(None, 0)))(p, perms)
    for k in range(perms.shape[0]):
        one = evaluate_assignment(p, perms[k])
        np.testing.assert_allclose(batched.total[k], one.total, rtol=1e-6)
        np.testing.assert_array_equal(
            batched.violations.uav_violated[k], one.violations.uav_violated
        )


# --------------------------------------------------------------------------- exact and DE


@pytest.mark.parametrize("seed,n", [(11, 4), (12, 5), (13, 5)])
def test_exact_matches_brute_force(seed, n):
    d = random_problem(seed, n, n_order=3, n_time=16)
    best = exact_assignment(problem(d), chunk=7)  # a chunk that does not divide n!
    want_total, _ = brute_force(d)
    np.testing.assert_allclose(best.total, want_total, rtol=1e-5)
    ref = ref_evaluate(d, best.perm.tolist())
    np.testing.assert_allclose(ref["total"], want_total, rtol=1e-5)


@pytest.mark.parametrize("seed,n", [(11, 4)])
def test_exact_all_is_the_branch_and_bound_optimum_bit_for_bit(seed, n):
    # plan()'s small-N exact (every permutation in one batch, no branch and bound) against
    # exact_assignment's branch and bound (same problems and shapes as the test above, so its
    # program is reused), and the float64 reference enumeration.
    from fdsjax._assign import _exact_all, _permutation_table
    from fdsjax._plan import _assign_stage

    d = random_problem(seed, n, n_order=3, n_time=16)
    p = problem(d)
    bnb = exact_assignment(p, chunk=7)
    table = jnp.asarray(_permutation_table(n))
    res, i = jax.jit(_exact_all)(p, table)
    assert np.array_equal(np.asarray(res.perm[i]), np.asarray(bnb.perm))
    # The same Eq. (11) up to the rounding of a batched against an unbatched program.
    np.testing.assert_allclose(res.total[i], bnb.total, rtol=1e-6)
    want_total, _ = brute_force(d)
    np.testing.assert_allclose(res.total[i], want_total, rtol=1e-5)
    # The stage with polish > 0 and exact: exact and the seed only, read from that batch.
    seed_perm = jnp.asarray(np.roll(np.arange(n), 1), jnp.int32)
    perm, best, methods, hist, found = _assign_stage(p, ADEA(population=5), jr.key(0), 3, 2,
                                                     seed_perm, True)
    assert bool(found)
    assert set(methods) == {"exact", "seed"} and int(best) == 0 and hist.shape == (0,)
    assert np.array_equal(np.asarray(perm), np.asarray(bnb.perm))
    one = evaluate_assignment(p, seed_perm)
    assert np.array_equal(methods["seed"].perm, seed_perm)
    assert int(methods["seed"].n_violations) == int(one.n_violations)
    np.testing.assert_allclose(methods["seed"].total, one.total, rtol=1e-6)
    np.testing.assert_allclose(methods["exact"].total, bnb.total, rtol=1e-6)
    assert float(methods["exact"].total) <= float(methods["seed"].total)


def test_exact_matches_brute_force_on_random_cost_matrices():
    """Distance-only objective on a random cost matrix (a linear assignment problem)."""
    rng = np.random.default_rng(3)
    for n in (4, 5):
        # Same shapes as the instances above (no recompilation); the order pairs can always
        # be met by waiting, and nothing else is constrained.
        d = random_problem(20 + n, n, n_order=3, n_time=16)
        cost = rng.uniform(10, 100, (n, n))
        d.update(
            length=cost,
            lam=0.0,
            min_sep=0.0,
            path_ok=np.ones((n, n), bool),
            max_range=1e4 * np.ones(n),
            max_time=1e4 * np.ones(n),
            need=np.ones(n),
            capacity=np.ones(n),
            wmax=1e4 * np.ones(n),
        )
        best = exact_assignment(problem(d), chunk=7)
        want = min(sum(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(n)))
        np.testing.assert_allclose(best.total, want, rtol=1e-6)
        _, cols = linear_sum_assignment(cost)
        assert best.perm.tolist() == cols.tolist()


def test_exact_rejects_large_teams():
    d = polyline_problem(np.zeros((9, 3)), np.ones((9, 3)))
    with pytest.raises(ValueError, match="N=9"):
        exact_assignment(problem(d))


def test_code_correction_round_trip():
    """The fitness sees corrected permutations, and written-back codes stay in the DE box."""
    n = 8
    lo, hi = code_bounds(n)
    perms = np.array(list(itertools.permutations(range(n)))[::97])
    # The box edges too: each value owns a cell of width 1, the edges decode to 0 and n - 1.
    rows = np.concatenate([perms, [lo, hi]]).astype(np.float32)
    back = jax.jit(
        jax.vmap(
            lambda c: correct_permutation(codes_from_permutation(correct_permutation(c, n)), n)
        )
    )(rows)
    np.testing.assert_array_equal(back[:-2], perms)
    assert back[-2, 0] == 0 and back[-1, 0] == n - 1
    codes = np.asarray(jax.vmap(codes_from_permutation)(jnp.asarray(perms)))
    assert np.all(codes >= lo) and np.all(codes <= hi)


DE_SOLVER = ADEA(population=40, groups=4)
DE_INSTANCES = (40, 41, 42)  # the first three of the instance seeds measured in the report


def de_runs(n: int, generations: int, polish: int):
    """Totals of 10 seeded DE runs on each of three random n x n instances, and the optima."""
    ds = [random_problem(s, n, n_order=3, n_time=16) for s in DE_INSTANCES]
    ps = [problem(d) for d in ds]
    optima = np.array([float(exact_assignment(p).total) for p in ps])
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *ps)
    keys = jr.split(jr.key(0), 10)

    def one(p, key):
        return solve_assignment(p, DE_SOLVER, key=key, generations=generations, polish=polish)

    # Compiled as a stage: its XLA level follows the tests' xla_level marker. The 6x6 test runs
    # its program longer than it compiles it (level 0 runs the DE ~4x slower): level 1. The
    # 8x8 one (polish, 100 generations) compiles longer: level 0 (loaded A/B, level 0 / 1:
    # 6x6 80 / 40 s and 52.5 / 50.2 s, 8x8 97 / 117 s).
    run = _xla.filter_jit(jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None)))
    res, hist = run(stacked, keys)
    assert hist.shape == (3, 10, generations)
    assert np.all(np.diff(np.asarray(hist), axis=-1) <= 0)  # best-so-far
    assert np.all(np.asarray(res.total) <= np.asarray(hist[..., -1]) * (1 + 1e-6))
    # Every reported result is a valid permutation scored by the same rules.
    perms = np.asarray(res.perm).reshape(-1, n)
    assert all(sorted(q) == list(range(n)) for q in perms.tolist())
    hits = np.isclose(np.asarray(res.total), optima[:, None], rtol=1e-6)
    # history[-1] is the DE's own best, before any polish.
    hits_de = np.isclose(np.asarray(hist[..., -1]), optima[:, None], rtol=1e-6)
    return hits, hits_de, np.asarray(res.total), optima


@pytest.mark.slow
@pytest.mark.xla_level(1)
def test_de_reaches_enumerated_optimum_6x6():
    """ADEA (NP 40, 4 groups, 60 generations) with code correction and Rule 2, no polish:
    the enumerated optimum in at least 9 of 10 seeds on each of three random instances."""
    hits, hits_de, totals, optima = de_runs(6, 60, polish=0)
    assert np.array_equal(hits, hits_de)
    assert np.all(hits.sum(axis=1) >= 9), (hits.sum(axis=1), totals, optima)


@pytest.mark.slow
def test_de_reaches_enumerated_optimum_8x8():
    """8 x 8 (NP 40, 100 generations): DE + polish reaches the optimum in at least 9 of 10
    seeds on each instance; DE alone in most runs (86 % measured over 12 instances)."""
    hits, hits_de, totals, optima = de_runs(8, 100, polish=8)
    assert np.all(hits.sum(axis=1) >= 9), (hits.sum(axis=1), totals, optima)
    assert hits_de.sum() >= 21, hits_de.sum(axis=1)  # DE alone: >= 70 % of the 30 runs
    assert np.all(hits >= hits_de)  # polishing never loses the optimum the DE found


# --------------------------------------------------------------------------- seed, local search


def test_incremental_move_scores_equal_full_evaluation():
    """A move re-scored on the changed UAVs' rows only gives the full evaluation's total,
    with order constraints delaying other UAVs (so more than the moved rows change)."""
    from fdsjax._assign import _evaluate, _lattice, _moves, _positions, _rows_total

    d = random_problem(3, 6, n_order=3, n_time=24)
    p = problem(d)
    q = jnp.asarray(np.random.default_rng(0).permutation(6), jnp.int32)
    res = _evaluate(p, q)
    sched = schedule(p, q)
    pos = _positions(p, q, sched, _lattice(p, sched), jnp.arange(6))  # [T, 3, N]
    cands = q[jnp.asarray(_moves(6))]
    inc = jax.jit(jax.vmap(lambda c: _rows_total(p, c, q, sched, res.violations.pair_distance,
                                                 pos, 6)))(cands)
    full = jax.jit(jax.vmap(lambda c: _evaluate(p, c).total))(cands)
    np.testing.assert_allclose(inc, full, rtol=1e-6)
    assert len(set(np.round(np.asarray(full), 3).tolist())) > 10  # the moves differ


@pytest.mark.parametrize("seed", [0, 1])
def test_seed_lower_bound_and_local_search(seed):
    from fdsjax._assign import _moves, assignment_seed, improve_assignment

    d = random_problem(seed, 5, n_order=2, n_time=16)
    p = problem(d)
    best = exact_assignment(p)
    info = assignment_seed(p)
    assert sorted(info["perm"].tolist()) == list(range(5))
    assert info["lower_bound"] <= float(best.total) + 1e-3
    dist = np.asarray(d["length"])
    assert info["distance_lower_bound"] == pytest.approx(dist[linear_sum_assignment(dist)].sum())
    start = evaluate_assignment(p, info["perm"])
    got = improve_assignment(p, info["perm"], rounds=50)
    assert float(got.total) <= float(start.total) + 1e-6
    # A local optimum: no swap or rotation of the result improves it (checked in full).
    cands = np.asarray(got.perm)[_moves(5)]
    totals = [float(evaluate_assignment(p, c).total) for c in cands]
    assert min(totals) >= float(got.total) - 1e-3


def test_seed_is_optimal_without_team_constraints():
    from fdsjax._assign import assignment_seed

    rng = np.random.default_rng(4)
    d = polyline_problem(rng.uniform(0, 100, (6, 3)), rng.uniform(0, 100, (6, 3)), lam=0.0)
    p = problem(d)
    info = assignment_seed(p)
    best = exact_assignment(p)
    assert float(evaluate_assignment(p, info["perm"]).total) == pytest.approx(float(best.total))
    assert info["lower_bound"] == pytest.approx(float(best.total), rel=1e-5)


def test_linear_sum_assignment_is_scipys_without_scipy_optimize():
    """The LSA `assignment_seed` uses (loaded without importing scipy.optimize) gives
    scipy.optimize's results: square, wide and tall costs, ties, inf entries, an infeasible
    cost matrix raising as scipy's does; and loading it imports no scipy.optimize (checked in
    a fresh interpreter: ~2 CPU-s, most of it importing jax)."""
    import subprocess
    import sys

    from fdsjax._assign import linear_sum_assignment as lsa

    rng = np.random.default_rng(11)
    for shape in [(1, 1), (5, 5), (4, 7), (7, 4), (16, 16), (9, 30)]:
        for ties in (False, True):
            c = rng.uniform(0, 10, shape)
            if ties:
                c = np.round(c)
            c[rng.uniform(size=shape) < 0.1] = np.inf
            try:
                want = linear_sum_assignment(c)
            except ValueError:
                with pytest.raises(ValueError):
                    lsa()(c)
                continue
            got = lsa()(c)
            for w, g in zip(want, got):
                np.testing.assert_array_equal(w, g)
    code = ("import sys; from fdsjax._assign import linear_sum_assignment as f; "
            "print(f()([[1.0, 0.0], [0.0, 1.0]])[1].tolist()); "
            "print(sorted(m for m in sys.modules if m.startswith('scipy.optimize')"
            " and m != 'scipy.optimize._lsap'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split("\n")
    assert out[0] == "[1, 0]" and out[1] == "[]", out


# --------------------------------------------------------------------------- input checks


def test_bad_inputs_raise_clear_errors():
    d = two_by_two()
    with pytest.raises(ValueError, match="square"):
        problem(dict(d, length=np.ones((2, 3))))
    with pytest.raises(ValueError, match="vmin must be <= vmax"):
        problem(dict(d, vmin=np.array([60.0, 30.0])))
    with pytest.raises(ValueError, match="wait window"):
        problem(dict(d, wmin=np.array([1.0, 0.0])))
    with pytest.raises(ValueError, match="order entries"):
        problem(dict(d, order=np.array([[0, 2]])))
    with pytest.raises(ValueError, match="length must be finite"):
        problem(dict(d, length=np.array([[np.inf, 1.0], [1.0, 1.0]])))
    with pytest.raises(ValueError, match="traj must have shape"):
        problem(dict(d, traj=d["traj"][..., :2]))
    with pytest.raises(ValueError, match="routes must have shape"):
        problem(dict(d, routes=np.zeros((2, 3), int)))
    with pytest.raises(ValueError, match="routes must hold distinct.*UAV 1"):
        problem(dict(d, routes=np.array([[0, 1], [1, 1]])))
    with pytest.raises(ValueError, match="routes must hold distinct.*UAV 0"):
        problem(dict(d, routes=np.array([[2], [1]])))
    p = problem(d)
    with pytest.raises(ValueError, match="permutation"):
        evaluate_assignment(p, jnp.array([0, 0]))
    with pytest.raises(ValueError, match="shape"):
        evaluate_assignment(p, jnp.array([0, 1, 2]))
    with pytest.raises(ValueError, match="together"):
        evaluate_assignment(p, jnp.array([0, 1]), speed=jnp.ones(2))
    with pytest.raises(ValueError, match="chunk"):
        exact_assignment(p, chunk=0)


def test_rule_two_fused_equals_init_step_and_evaluates_once():
    """The Rule 2 wrapper under `solve` (the inner solver's trials and the redraw's random
    permutations scored in one batch, the seed inside the initial batch) gives what its own
    `init` and `step` give, compiled (the program before), and puts Eq. (11) into the
    program once."""
    import equinox as eqx

    from fdsjax._assign import _fitness, _RuleTwo, assignment_seed, code_bounds
    from fdsjax._de import Problem, solve

    p = problem(random_problem(5, 5, n_order=2, n_time=16))
    seed = jnp.asarray(assignment_seed(p)["perm"])
    run = _RuleTwo(ADEA(population=10, groups=2), 5, 2, seed)
    assert run.fusable
    prob = Problem(_fitness, *code_bounds(5), p)
    gens = 6
    sol = solve(run, prob, key=jr.key(3), generations=gens)

    @eqx.filter_jit
    def loop(key):
        keys = jr.split(key, gens + 1)
        step = lambda st, k: run.step(k, st, prob)
        return jax.lax.scan(step, run.init(keys[0], prob), keys[1:])

    state, info = loop(jr.key(3))
    np.testing.assert_array_equal(sol.state.population, state.population)
    np.testing.assert_allclose(sol.state.fitness, state.fitness, rtol=1e-6)
    np.testing.assert_allclose(sol.history, info.best_f, rtol=1e-6)
    # Each call of the objective in the program is one copy of Eq. (11) (the wrapper's own
    # init and step hold four: population, seed, trials, redraw). Counted as the jitted
    # objective's calls in the program's jaxpr (a shape-only trace, `jax.eval_shape`, adds none).
    def eq11_objective(x, a):
        return _fitness(x, a)

    cprob = Problem(jax.jit(eq11_objective), *code_bounds(5), p)
    jaxpr = jax.make_jaxpr(lambda k: solve(run, cprob, key=k, generations=gens).best_f)(jr.key(0))
    assert str(jaxpr).count("name=eq11_objective") == 1


def test_redraw_permutations_are_uniform():
    """The redraw's random permutations (ranks of random words): valid, and uniform over the
    3! = 6 permutations of 3 (chi-square against equal counts)."""
    from scipy.stats import chisquare

    from fdsjax._assign import _random_perms

    perms = np.asarray(_random_perms(jr.key(5), 3, 6000, jnp.int32))
    assert all(sorted(q) == [0, 1, 2] for q in perms.tolist())
    codes = perms @ np.array([9, 3, 1])
    counts = np.array([np.sum(codes == c) for c in np.unique(codes)])
    assert counts.size == 6 and chisquare(counts).pvalue > 1e-3


def with_routes(d: dict, k: int, seed: int) -> tuple[dict, np.ndarray]:
    """``d`` with candidate routes: each UAV's ``k`` random mission points (always its
    identity one, so a permutation on routes exists), the others placeholders (path not ok)."""
    rng = np.random.default_rng(seed)
    n = len(d["vmin"])
    routes = np.stack([np.sort(np.r_[i, rng.choice(np.delete(np.arange(n), i), k - 1,
                                                    replace=False)]) for i in range(n)])
    on = np.zeros((n, n), bool)
    on[np.arange(n)[:, None], routes] = True
    return dict(d, routes=routes, path_ok=d["path_ok"] & on), on


def route_perms(on: np.ndarray, count: int, seed: int) -> np.ndarray:
    """Random permutations, most of them on routes where the greedy draw finds one (UAVs in a
    random order each take a random free mission point on its routes, else any free one)."""
    rng = np.random.default_rng(seed)
    n = on.shape[0]
    out = []
    for _ in range(count):
        free, perm = set(range(n)), np.zeros(n, int)
        for i in rng.permutation(n):
            opts = sorted(j for j in free if on[i, j]) or sorted(free)
            perm[i] = rng.choice(opts)
            free.remove(perm[i])
        out.append(perm)
    return np.stack(out)


def test_placeholders_take_no_part_in_separation():
    """With ``routes`` (candidate pairs), a UAV on a mission point outside its routes flies a
    placeholder: its separation is not judged (the float64 reference with those UAVs' rows of
    the separation matrix struck out), and it counts its path violation plus the N - 1
    separations it cannot be judged for; on routes the evaluation is the one without
    ``routes``."""
    from fdsjax._assign import _evaluate

    from fdsjax._assign import _lattice, _positions, _rows

    d0 = random_problem(21, 6, n_order=2, n_time=32)
    d, on = with_routes(d0, 3, 21)
    p, p0 = problem(d), problem(dict(d0, path_ok=d["path_ok"]))
    perms = route_perms(on, 12, 21)

    def rows(p, q):  # the incremental rows (local search) of every UAV
        sched = schedule(p, q)
        times = _lattice(p, sched)
        return _rows(p, q, sched, times, _positions(p, q, sched, times, jnp.arange(6)),
                     jnp.arange(6))

    # The users' options for the assignment stage (CPU_OPTIONS + ASSIGN_OPTIONS: level 2, the
    # classic emitters), not the suite's level 0 (tests/conftest.py): the rows' equality with
    # the full evaluation, bit for bit, is the users' program's.
    from fdsjax._xla import ASSIGN_OPTIONS, CPU_OPTIONS

    batch = jax.jit(jax.vmap(lambda p, q: (_evaluate(p, q), rows(p, q)), in_axes=(None, 0)),
                    compiler_options={**CPU_OPTIONS, **ASSIGN_OPTIONS})
    (res, inc), (res0, _) = batch(p, jnp.asarray(perms)), batch(p0, jnp.asarray(perms))
    placeholders = 0
    for b, perm in enumerate(perms):
        r = jax.tree_util.tree_map(lambda x: x[b], res)
        ref_s = ref_schedule(d, perm)
        sep = ref_separation_grid(d, perm, ref_s)
        off = ~on[np.arange(6), perm]
        placeholders += int(off.any())
        sep[off, :] = sep[:, off] = np.inf
        ref = ref_evaluate(d, perm, sep=sep)
        got = [(i, j) for i in range(6) for j in range(i + 1, 6)
               if r.violations.pair_violated[i, j]]
        assert got == ref["pairs"]
        assert np.isinf(np.asarray(r.violations.pair_distance)[off]).all()
        # Each placeholder also counts the 5 separations it cannot be judged for.
        extra = 5 * int(off.sum())
        assert int(r.n_violations) == ref["count"] + extra
        np.testing.assert_allclose(r.total, ref["total"] + d["tau"] * d["violation"] * extra,
                                   rtol=1e-5)
        # The local search's incremental rows: the full evaluation's, placeholders included.
        np.testing.assert_array_equal(inc[b], r.violations.pair_distance)
        if not off.any():  # on routes: what the problem without routes gives
            assert int(res0.n_violations[b]) == int(r.n_violations)
            np.testing.assert_allclose(res0.total[b], r.total, rtol=1e-6)
    assert 0 < placeholders < len(perms)


@pytest.mark.parametrize("seed", [1, 5])
def test_no_assignment_trades_separation_conflicts_for_a_placeholder(seed):
    """In a dense team (min_sep 25), flying a UAV with separation conflicts on a pair never
    searched dropped its conflicts for one path violation: the optimum of the old count flies
    placeholders (checked here on the reference). A placeholder counts its path and the N - 1
    separations it cannot be judged for, so the exact optimum is the float64 brute force's
    under that rule, and it flies searched routes only."""
    n = 6
    d0 = random_problem(seed, n, n_order=0, n_time=24)
    d, on = with_routes(dict(d0, min_sep=25.0), 3, seed)
    old, new = [], []
    for perm in itertools.permutations(range(n)):
        perm = np.array(perm)
        sep = ref_separation_grid(d, perm, ref_schedule(d, perm))
        off = ~on[np.arange(n), perm]
        sep[off, :] = sep[:, off] = np.inf
        r = ref_evaluate(d, perm, sep=sep)
        extra = (n - 1) * int(off.sum())
        old.append((r["total"], int(off.sum())))
        new.append((r["total"] + d["tau"] * d["violation"] * extra, int(off.sum())))
    assert min(old)[1] > 0  # the old count's optimum flies a placeholder
    best = min(new)
    assert best[1] == 0
    got = exact_assignment(problem(d))
    assert on[np.arange(n), np.asarray(got.perm)].all()
    np.testing.assert_allclose(float(got.total), best[0], rtol=1e-5)


@pytest.mark.parametrize("seed,n,n_order,k,bound", [(0, 7, 0, None, False), (4, 10, 2, None, False),
                                                   (4, 10, 2, 4, False), (4, 10, 2, 4, True)])
def test_separation_table_gives_the_full_evaluation_bit_for_bit(seed, n, n_order, k, bound):
    """The DE's Eq. (11) with separation looked up in the precomputed, pruned table (rows of
    the UAVs an order constraint delays recomputed) equals the full evaluation exactly, on
    random permutations; and on a table whose lattice does not match, the batch falls back
    to the full evaluation. With candidate ``routes`` (k per UAV) the table holds only those
    (placeholders neither bounded nor scanned) and still gives the full evaluation's totals,
    on permutations on routes and on placeholders alike."""
    import equinox as eqx

    from fdsjax._assign import _batch_totals, _evaluate, _sep_table, _table_totals, _use_table

    d = random_problem(seed, n, n_order=n_order, n_time=96 if bound else 24)
    d["sep_bound"] = bound  # the sound bound between instants: the table's numbers too
    if k is None:
        rng = np.random.default_rng(seed)
        perms = np.stack([rng.permutation(n) for _ in range(300)])
    else:
        d, on = with_routes(d, k, seed)
        perms = route_perms(on, 300, seed)
        placeholder = (~on[np.arange(n), perms]).any(axis=1)
        assert 50 < placeholder.sum() < 250  # both kinds
    p = problem(d)
    perms = jnp.asarray(perms, jnp.int32)
    assert _use_table(p)
    table = jax.jit(_sep_table)(p)
    kk = n if k is None else k
    assert table.viol.shape == (n * (n - 1) // 2, kk, kk)
    assert 0 < int(table.n_exact) < np.asarray(table.viol).size  # pruned, not everything
    res = jax.jit(jax.vmap(lambda q: _evaluate(p, q, with_time=False)))(perms)
    full, n_sep = res.total, np.asarray(res.violations.pair_violated).sum(axis=(1, 2))
    assert 0 < np.sum(n_sep > 0) < perms.shape[0]  # separation matters on some
    if k is not None:
        assert 0 < np.sum(n_sep[~placeholder] > 0) < np.sum(~placeholder)
    totals = jax.jit(_table_totals)
    np.testing.assert_array_equal(totals(p, table, perms), full)
    # The DE's batch evaluation without the table (one scan, the batch inner): the same.
    np.testing.assert_array_equal(jax.jit(_batch_totals)(p, perms), full)
    off = eqx.tree_at(lambda t: t.hi, table, table.hi + 1)
    np.testing.assert_array_equal(totals(p, off, perms), full)


@pytest.mark.parametrize("seed", [4, 1])
def test_timed_table_gives_the_full_evaluation_bit_for_bit(seed):
    """Where order constraints delay UAVs and no `_SepTable` is built (Experiment 2's case),
    the DE's Eq. (11) with separation looked up per pair of the UAVs' motions (`_TimedTable`)
    equals the full evaluation exactly, on every permutation (N = 6, exhaustive). The table's
    motions are the float64 reference schedule's, delayed UAVs included. An individual whose
    motions were all found gets the full evaluation's separation count from the lookup alone
    (on delayed UAVs that conflict too); a batch with a motion not found (an ulp apart, or
    delayed through an order chain) or on another lattice falls back to the full scan."""
    import equinox as eqx

    from fdsjax._assign import (_evaluate, _timed_lookup, _timed_table, _timed_totals,
                                _use_table, _use_timed)

    d = random_problem(seed, 6, n_order=3, n_time=24)
    p = problem(d)
    assert not _use_table(p) and _use_timed(p)
    table = jax.jit(_timed_table)(p)
    r_rows = 6 + 3 * 6  # M + O N motions per UAV
    assert table.viol.shape == (15, r_rows, r_rows)
    assert 0 < int(table.n_exact) < np.asarray(table.viol).size  # pruned, not everything
    perms = jnp.asarray(list(itertools.permutations(range(6))), jnp.int32)
    res = jax.jit(jax.vmap(lambda q: _evaluate(p, q, with_time=False)))(perms)
    full = np.asarray(res.total)
    pv = np.asarray(res.violations.pair_violated)
    n_sep, ok, sched, _ = jax.jit(_timed_lookup)(p, table, perms)
    n_sep, ok = np.asarray(n_sep), np.asarray(ok)
    route, wait, ft = (np.asarray(x) for x in (table.route, table.wait, table.ft))
    delayed = np.asarray(sched.wait) != d["wmin"]
    for b in range(0, 720, 7):  # the table lists the reference schedule's motions
        q = np.asarray(perms[b])
        ref = ref_schedule(d, q)
        for i in range(6):
            rows = route[i] == q[i]
            near = (np.abs(wait[i] - ref["wait"][i]) <= 1e-5 * (1 + ref["wait"][i]))
            near &= np.abs(ft[i] - ref["flight"][i]) <= 1e-5 * (1 + ref["flight"][i])
            assert np.any(rows & near)
    # The lookup alone, where every motion was found: the full evaluation's count.
    np.testing.assert_array_equal(n_sep[ok], pv[ok].sum(axis=(1, 2)) // 2)
    hard = ok & np.array([pv[b][delayed[b]].any() for b in range(720)])
    assert hard.sum() > 0  # delayed UAVs that conflict, decided by the lookup
    assert ok.mean() > 0.7
    totals = jax.jit(_timed_totals)
    np.testing.assert_array_equal(totals(p, table, perms), full)
    # A batch of the DE's size that the lookup decides alone, and the same batch falling back
    # (the reference at the same batch shape: XLA's CPU division rounds by the program).
    some = perms[np.flatnonzero(ok)[:60]]
    ref = jax.jit(jax.vmap(lambda q: _evaluate(p, q, with_time=False).total))(some)
    np.testing.assert_array_equal(totals(p, table, some), ref)
    off = eqx.tree_at(lambda t: t.hi, table, table.hi + 1)
    np.testing.assert_array_equal(totals(p, off, some), ref)
    # Motions an ulp apart are not found: the batch falls back to the full scan.
    nudged = eqx.tree_at(lambda t: t.ft, table, jnp.nextafter(table.ft, jnp.inf))
    assert not np.asarray(jax.jit(_timed_lookup)(p, nudged, some)[1]).any()
    np.testing.assert_array_equal(totals(p, nudged, some), ref)


def test_local_search_with_the_table_takes_the_moves_of_the_full_evaluation():
    """The local search on the separation table (every total from the branch and bound's one
    `_table_totals`, the incumbent's from its first pass) is best-improvement on Eq. (11):
    each round it takes the move of least full-evaluation total (the first of equal ones)
    while that beats the incumbent; with candidate routes and placeholders."""
    from fdsjax._assign import _evaluate, _local_search_perm, _moves, _sep_table

    d, on = with_routes(random_problem(4, 10, n_order=2, n_time=24), 4, 4)
    p = problem(d)
    start = jnp.asarray(route_perms(on, 1, 7)[0], jnp.int32)
    table = jax.jit(_sep_table)(p)
    got, moves = jax.jit(lambda q, t: _local_search_perm(p, q, 6, table=t))(start, table)
    totals = jax.jit(jax.vmap(lambda q: _evaluate(p, q, with_time=False).total))
    q, taken = np.asarray(start), 0
    cur = float(totals(jnp.asarray(q)[None])[0])
    for _ in range(6):
        cands = q[_moves(10)]
        tot = np.asarray(totals(jnp.asarray(cands)))
        b = int(np.argmin(tot))
        if not tot[b] < cur:
            break
        q, cur, taken = cands[b], float(tot[b]), taken + 1
    np.testing.assert_array_equal(got, q)
    assert int(moves) == taken > 0  # the same moves, and some were taken


@pytest.mark.parametrize("case", ["sep", "timed"])
def test_assign_stage_without_the_fallback_is_the_strict_stage(case):
    """`plan` first runs the assignment stage without the separation table's fallback to the
    full evaluation (``strict=False``). Where it says every lookup was found, its searches are
    the strict stage's bit for bit (the chosen permutation, every method's permutation and
    total, the DE's history): on a `_SepTable` problem with candidate routes (DE and local
    search) and on a `_TimedTable` one (DE and the exact branch and bound). The flag is the
    lookups' own: `_table_totals` without the fallback reports a batch of found motions as
    found, with the strict totals, and one with a motion an ulp apart as not found. (At the
    tests' level 0 one reported arrival of the sep case is an ulp apart, XLA rounding the
    final evaluation by the program around it; on the users' options, level 2, every leaf
    was equal, as on Experiment 2, swarm24 and row64.)"""
    import equinox as eqx

    from fdsjax._assign import _maybe_table, _table_totals, _timed_lookup, _use_table, _use_timed
    from fdsjax._plan import _assign_stage

    if case == "sep":
        d, on = with_routes(random_problem(4, 10, n_order=2, n_time=24), 4, 4)
        seed_perm = jnp.asarray(route_perms(on, 1, 7)[0], jnp.int32)
        polish, exact = 2, False
    else:
        d = random_problem(4, 6, n_order=3, n_time=24)
        seed_perm = jnp.arange(6, dtype=jnp.int32)
        polish, exact = 0, True  # the paper's DE beside the branch and bound, as Experiment 2
    p = problem(d)
    assert _use_table(p) if case == "sep" else _use_timed(p)
    args = (p, ADEA(population=10), jr.key(3), 3, polish, seed_perm, exact, False)
    strict = _assign_stage(*args, True)
    lookup = _assign_stage(*args, False)
    assert bool(strict[4]) and bool(lookup[4])  # the strict stage always stands
    for x, y in ((strict[0], lookup[0]), (strict[1], lookup[1]), (strict[3], lookup[3])):
        np.testing.assert_array_equal(x, y)
    assert set(strict[2]) == set(lookup[2]) == ({"de", "seed", "local_search", "de_local_search"}
                                                if case == "sep" else {"de", "exact"})
    for m in strict[2]:
        np.testing.assert_array_equal(strict[2][m].perm, lookup[2][m].perm)
        np.testing.assert_array_equal(strict[2][m].total, lookup[2][m].total)
        for x, y in zip(jax.tree_util.tree_leaves(strict[2][m]),
                        jax.tree_util.tree_leaves(lookup[2][m])):
            np.testing.assert_allclose(x, y, rtol=1e-6)
    if case == "timed":
        table = jax.jit(_maybe_table)(p)
        perms = jnp.asarray(list(itertools.permutations(range(6))), jnp.int32)
        ok = np.asarray(jax.jit(_timed_lookup)(p, table, perms)[1])
        look = jax.jit(lambda t, q: _table_totals(p, t, q, False))
        some = perms[np.flatnonzero(ok)[:60]]
        tot, found = look(table, some)
        assert bool(found)
        np.testing.assert_array_equal(tot, jax.jit(lambda q: _table_totals(p, table, q))(some))
        nudged = eqx.tree_at(lambda t: t.ft, table, jnp.nextafter(table.ft, jnp.inf))
        assert not bool(look(nudged, some)[1])


def test_order_chains_run_the_strict_assignment_stage_first():
    """`plan` skips the lookup-only assignment stage where order pairs form a chain (a UAV
    delayed through it flies a motion the timed table does not list): a mission point that
    is the later of one pair and the earlier of another."""
    from fdsjax._plan import _chained

    assert not _chained(np.zeros((0, 2), int))
    assert not _chained([[2, 1], [4, 1], [7, 0], [6, 3]])  # Experiment 2's: no chain
    assert _chained([[0, 1], [1, 2]])
    assert _chained([[3, 0], [5, 4], [0, 2]])


@pytest.mark.parametrize("seed,n_order", [(4, 3), (1, 0)])
def test_method_scores_match_the_float64_reference(seed, n_order):
    """`_method_scores` (what `plan()` reports of each assignment method): the total and the
    violation count of every permutation in a batch against the float64 reference, with the
    timed table's lookup (order constraints, Experiment 2's case; strict and not), with the
    separation table's (no order constraints, the swarms' case; looked up where not strict),
    and with one closest-approach scan for the batch (no table). N = 6, 40 permutations,
    separation conflicts among them."""
    from fdsjax._assign import _method_scores, _sep_table, _timed_table, _use_table, _use_timed

    d = random_problem(seed, 6, n_order=n_order, n_time=24)
    p = problem(d)
    rng = np.random.default_rng(7 + seed)
    perms = np.stack([np.arange(6)] + [rng.permutation(6) for _ in range(39)])
    refs = [ref_evaluate(d, q) for q in perms]
    want_total = np.array([r["total"] for r in refs])
    want_count = np.array([r["count"] for r in refs])
    assert any(r["pairs"] for r in refs)  # separation counts in some
    tables = [None]
    if n_order:
        assert _use_timed(p)
        tables.append(jax.jit(_timed_table)(p))
    else:
        assert _use_table(p)
        tables.append(jax.jit(_sep_table)(p))
    for table in tables:
        for strict in (True, False):
            score, found = jax.jit(_method_scores, static_argnums=3)(p, table, perms, strict)
            assert bool(found)
            np.testing.assert_array_equal(np.asarray(score.perm), perms)
            np.testing.assert_array_equal(np.asarray(score.n_violations), want_count)
            np.testing.assert_allclose(np.asarray(score.total), want_total, rtol=1e-5)


@pytest.mark.parametrize("seed,n_order,kind", [(4, 3, "timed"), (2, 1, "sep"), (1, 2, None)])
def test_exact_with_extras_scores_them_and_keeps_the_optimum(seed, n_order, kind):
    """`_exact_perm(extra=...)` (the assignment stage's other methods scored in a pass of the
    branch and bound's own): the optimum is the float64 brute force's over all 120
    permutations (N = 5, chunks of 16), and each extra's total and violation count are the
    float64 reference's; with each separation table kind (a `_TimedTable`, a `_SepTable`
    with one delayed UAV's rows recomputed, none: the full scan), strict and not."""
    from fdsjax._assign import (_exact_perm, _maybe_table, _permutation_table, _use_table,
                                _use_timed)

    d = random_problem(seed, 5, n_order=n_order, n_time=24)
    p = problem(d)
    if kind is not None:
        assert _use_timed(p) == (kind == "timed") and _use_table(p) == (kind == "sep")
    table = None if kind is None else jax.jit(_maybe_table)(p)
    full = _permutation_table(5)
    refs = [ref_evaluate(d, q) for q in full]
    tot = np.array([r["total"] for r in refs])
    count = np.array([r["count"] for r in refs])
    assert len(np.unique(count)) > 1  # violation counts that differ
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(full), 7, replace=False)
    extra = jnp.asarray(full[pick])
    for strict in (True, False) if kind else (True,):
        ex, rest, found = jax.jit(
            lambda p, t, e, s=strict: _exact_perm(p, jnp.asarray(full), 16, t, s, extra=e))(
            p, table, extra)
        assert bool(found)
        best = int(np.flatnonzero((full == np.asarray(ex.perm)).all(axis=1))[0])
        np.testing.assert_allclose(tot[best], tot.min(), rtol=1e-6)  # the optimum
        assert int(ex.n_violations) == count[best]
        np.testing.assert_allclose(float(ex.total), tot.min(), rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(rest.perm), full[pick])
        np.testing.assert_array_equal(np.asarray(rest.n_violations), count[pick])
        np.testing.assert_allclose(np.asarray(rest.total), tot[pick], rtol=1e-5)


def test_de_without_the_write_back_is_the_de_with_it():
    """The assignment DE with ADEA corrects its trials by the evaluation's own decoding before
    the greedy selection, instead of writing the selected population back (Rule 2) after it
    (`_RuleTwo._selects`): the same final population (integer codes), fitness, best and
    history bit for bit as with the write-back, with either separation table (a `_SepTable`,
    a `_TimedTable`), its lookups strict and not. N = 5, population 10, 6 generations."""
    from fdsjax._assign import _fitness, _maybe_table, _RuleTwo, _RuleTwoTable, code_bounds
    from fdsjax._de import ADEA, Problem, solve

    runs = {}
    for n_order in (0, 3):
        p = problem(random_problem(3, 5, n_order=n_order, n_time=24))
        table = jax.jit(_maybe_table)(p)
        assert table is not None
        for selects in (True, False):
            prop = _RuleTwo._selects
            try:
                _RuleTwo._selects = property(lambda self, v=selects: v)
                for strict in (True, False):
                    run = _RuleTwoTable(ADEA(population=10), 5, 2, jnp.arange(5, dtype=jnp.int32),
                                        table, strict)
                    sol = jax.jit(lambda p, k, run=run: solve(
                        run, Problem(_fitness, *code_bounds(5), p), key=k, generations=6))(
                        p, jr.key(1))
                    st = sol.state
                    runs[selects, n_order, strict] = [np.asarray(x) for x in (
                        st.population, st.fitness, st.best_x, st.best_f, sol.history)]
            finally:
                _RuleTwo._selects = prop
    assert len(runs) == 8
    for key in [k for k in runs if k[0]]:
        pop = runs[key][0]
        np.testing.assert_array_equal(pop, np.round(pop))  # Rule 2: corrected codes
        for a, b in zip(runs[key], runs[(False,) + key[1:]], strict=True):
            np.testing.assert_array_equal(a, b)
