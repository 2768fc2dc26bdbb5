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

The setting: ``"auto"`` (all pairs while M <= `AUTO_ALL_UP_TO`, else `AUTO_K` per UAV),
``"all"``, or an integer K in [1, M] (K = M: all pairs). Pairs not searched are marked
(`fdsjax.PairsSolution.searched` False, rung -1) and never feasible; see `fdsjax._pairs`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["AUTO_ALL_UP_TO", "AUTO_K", "COLUMN_UAVS", "candidates_per_uav", "candidate_pairs"]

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
