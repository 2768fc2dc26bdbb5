"""Candidate pairs: which mission points each UAV's pair search considers (``planner.pair_candidates``).

The assignment flies N of the N·M pairs, yet the pair search's time is linear in the pairs
it searches. So, as multi-robot task allocation does with candidate lists, each UAV may
search only its K nearest mission points (straight-line 3D distance, ties to the lower
index), plus always its pair of the distance-only optimal assignment
(`scipy.optimize.linear_sum_assignment` on those distances), which replaces the UAV's K-th
nearest when it is not already among them. So a complete matching exists among the
candidates (N <= M: every UAV has one; N > M: every mission point has one).

Every mission point is also searched by at least `COLUMN_UAVS` UAVs where the slots allow:
a mission point far from the UAVs is among nobody's K nearest, and was searched by its
matching's UAV alone; if that one route came out infeasible, no feasible pair was left for it
and the plan was infeasible (the stress harness's swarm32, round 9). Such a mission point
takes a slot from its nearest UAVs, each giving up its farthest candidate that is not its
matching's pair and stays searched by more than `COLUMN_UAVS` UAVs without it.

Candidates are chosen before any path is known, so they cannot see that a mission point is
reachable from few directions. `plan()` therefore repairs them (`fdsjax._pairs.repair_pairs`):
when the feasible pairs admit no complete assignment, `deficient` finds a set of mission points
(or UAVs) with fewer feasible partners than members, and `repair_candidates` gives every UAV its
nearest pairs of that set not yet searched, N·K of them, searched by the first search's compiled
program; at most `REPAIR_ROUNDS` rounds. (The stress harness's swarm64, round 10: an outlying
cluster of 10 mission points, each searched by 3 UAVs, 9 UAVs in all, one of the points
feasible from 3 UAVs of 64: INFEASIBLE without, feasible with one round.)

The setting: ``"auto"`` (all pairs while M <= `AUTO_ALL_UP_TO`, else `AUTO_K` per UAV),
``"all"``, or an integer K in [1, M] (K = M: all pairs). Pairs not searched are marked
(`fdsjax.PairsSolution.searched` False, rung -1) and never feasible; see `fdsjax._pairs`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["AUTO_ALL_UP_TO", "AUTO_K", "COLUMN_UAVS", "REPAIR_ROUNDS", "candidates_per_uav",
           "candidate_pairs", "deficient", "repair_candidates"]

#: ``"auto"`` searches every pair while the scenario has at most this many mission points.
AUTO_ALL_UP_TO = 16
#: ``"auto"``'s K beyond that (chosen by measurement: README, "Candidate pairs").
AUTO_K = 12
#: Every mission point is searched by at least this many UAVs (where N·K slots allow).
COLUMN_UAVS = 3


def candidates_per_uav(setting, n_targets: int) -> int | None:
    """K, the mission points each UAV searches, or None for all of them.

    ``setting`` is ``planner.pair_candidates`` (``"auto"``, ``"all"`` or an int in [1, M]).
    """
    m = int(n_targets)
    if setting == "all":
        return None
    if setting == "auto":
        return None if m <= AUTO_ALL_UP_TO else (AUTO_K if AUTO_K < m else None)
    if isinstance(setting, bool) or not isinstance(setting, (int, np.integer)):
        raise ValueError(f"planner.pair_candidates: expected 'auto', 'all' or an integer, "
                         f"got {setting!r}")
    k = int(setting)
    if not 1 <= k <= m:
        raise ValueError(f"planner.pair_candidates: must be in [1, {m}] (the mission points), "
                         f"got {k}")
    return None if k == m else k


def candidate_pairs(starts, targets, k: int, *, column_uavs: int = COLUMN_UAVS) -> np.ndarray:
    """``[N, K]`` int32: UAV i's candidate mission points, ascending by index.

    Its K nearest by straight-line 3D distance (float64; ties to the lower index), with
    its pair of the distance-only optimal assignment (scipy's ``linear_sum_assignment`` on
    those distances) replacing the K-th nearest when not already among them. Then every
    mission point searched by fewer than ``c = min(column_uavs, N)`` UAVs (in the order of
    (UAVs searching it, index)) takes slots from the UAVs not searching it, nearest first
    (ties to the lower index): each gives up its farthest candidate (ties: the higher index)
    that is not its matching's pair and is searched by more than ``c`` UAVs, until the
    mission point has ``c`` or no UAV has such a candidate. ``column_uavs=0``: the K nearest
    and the matching only.
    """
    from scipy.optimize import linear_sum_assignment

    u = np.asarray(starts, np.float64)
    t = np.asarray(targets, np.float64)
    n, m = u.shape[0], t.shape[0]
    if not 1 <= k <= m:
        raise ValueError(f"pair candidates: K must be in [1, {m}], got {k}")
    d = np.sqrt(np.sum((u[:, None, :] - t[None, :, :]) ** 2, axis=-1))
    near = np.argsort(d, axis=1, kind="stable")[:, :k].copy()  # stable: ties to the lower index
    rows, cols = linear_sum_assignment(d)
    match = np.full(n, -1)
    for i, j in zip(rows, cols):
        match[i] = j
        if j not in near[i]:
            near[i, k - 1] = j  # the K-th nearest gives way
    _cover_columns(near, d, match, min(int(column_uavs), n))
    return np.sort(near, axis=1).astype(np.int32)


def _cover_columns(near, d, match, c: int) -> None:
    """Give every mission point ``c`` searching UAVs where slots allow (in place; see
    `candidate_pairs`)."""
    n, m = d.shape
    has = np.zeros((n, m), bool)
    has[np.arange(n)[:, None], near] = True
    cover = has.sum(axis=0)
    for j in sorted(range(m), key=lambda q: (cover[q], q)):
        for i in sorted(range(n), key=lambda a: (d[a, j], a)):
            if cover[j] >= c:
                break
            if has[i, j]:
                continue
            # UAV i's farthest candidate it can give up (not its matching's pair, searched by
            # more than c UAVs); ties to the higher index.
            free = [s for s in range(near.shape[1])
                    if near[i, s] != match[i] and cover[near[i, s]] > c]
            if not free:
                continue
            s = max(free, key=lambda q: (d[i, near[i, q]], near[i, q]))
            old = near[i, s]
            near[i, s] = j
            has[i, old], has[i, j] = False, True
            cover[old] -= 1
            cover[j] += 1


#: `plan()`'s candidate repair: at most this many extra pair searches (each of N·K new pairs).
REPAIR_ROUNDS = 2


def deficient(feasible) -> tuple[str, np.ndarray] | None:
    """Where the feasible pairs admit no complete assignment: None when ``feasible`` ([N, M]
    bool) holds a matching of min(N, M) pairs, else ``(side, X)``: ``side`` ``"uav"`` or
    ``"target"``, ``X`` (ascending int) a set of that side's vertices with fewer feasible
    partners than members (a Hall violator), so that no assignment among these pairs is
    feasible until some pair of X's is searched anew.

    X is König's: every vertex of the side that an alternating path (unmatched edge, matched
    edge, ...) from one of its vertices left unmatched by a maximum matching reaches; its
    partners are all matched into X, one fewer at least. The sides searched are those that
    must be covered (the UAVs when N <= M, the mission points when N >= M; both when equal:
    the smaller X).
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_bipartite_matching

    f = np.asarray(feasible, bool)
    n, m = f.shape
    sides = [s for s, ok in (("uav", n <= m), ("target", n >= m)) if ok]
    best = None
    for side in sides:
        a = f if side == "uav" else f.T
        mate = maximum_bipartite_matching(csr_matrix(a.astype(np.int8)), perm_type="column")
        if int(np.count_nonzero(mate >= 0)) == min(n, m):
            return None
        owner = {int(j): i for i, j in enumerate(mate) if j >= 0}
        free = [i for i in range(a.shape[0]) if mate[i] < 0]
        seen, reached, stack = set(free), set(), list(free)
        while stack:
            i = stack.pop()
            for j in np.nonzero(a[i])[0].tolist():
                if j not in reached:
                    reached.add(j)
                    o = owner.get(j)
                    if o is not None and o not in seen:
                        seen.add(o)
                        stack.append(o)
        x = np.array(sorted(seen), dtype=np.int64)
        if best is None or x.size < best[1].size:
            best = (side, x)
    return best


def repair_candidates(starts, targets, searched, side: str, x, k: int) -> np.ndarray:
    """``[N, K]`` int32, ascending: the pairs `plan()` searches next where `deficient` found
    the Hall violator ``(side, x)`` among the pairs searched so far (``searched``, [N, M]).

    Every UAV takes, nearest first (straight-line 3D distance, float64, ties to the lower
    index), the pairs of X it has not searched (``side == "target"``: the mission points of X;
    ``"uav"``: every mission point, for the UAVs of X), then its nearest other pairs not
    searched, K in all; pairs already searched only where a UAV has fewer than K left (they
    are searched again with another key). N·K pairs, the shape of the first search, so its
    compiled program runs them.
    """
    u = np.asarray(starts, np.float64)
    t = np.asarray(targets, np.float64)
    s = np.asarray(searched, bool)
    n, m = s.shape
    if not 1 <= k <= m:
        raise ValueError(f"pair candidates: K must be in [1, {m}], got {k}")
    if side not in ("uav", "target"):
        raise ValueError(f"side: expected 'uav' or 'target', got {side!r}")
    xs = set(np.asarray(x).tolist())
    d = np.sqrt(np.sum((u[:, None, :] - t[None, :, :]) ** 2, axis=-1))
    out = np.empty((n, k), np.int32)
    for i in range(n):
        order = np.argsort(d[i], kind="stable").tolist()
        new = [j for j in order if not s[i, j]]
        want = [(j in xs) if side == "target" else (i in xs) for j in new]
        first = [j for j, w in zip(new, want) if w]
        rest = [j for j, w in zip(new, want) if not w]
        pick = (first + rest + [j for j in order if s[i, j]])[:k]
        out[i] = sorted(pick)
    return out
