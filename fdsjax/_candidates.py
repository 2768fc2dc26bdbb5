"""Candidate pairs: which mission points each UAV's pair search considers (``planner.pair_candidates``).

The assignment flies N of the N·M pairs, yet the pair search's time is linear in the pairs
it searches. So, as multi-robot task allocation does with candidate lists, each UAV may
search only its K nearest mission points (straight-line 3D distance, ties to the lower
index), plus always its pair of the distance-only optimal assignment
(`scipy.optimize.linear_sum_assignment` on those distances), which replaces the UAV's K-th
nearest when it is not already among them. So a complete matching exists among the
candidates (N <= M: every UAV has one; N > M: every mission point has one).

The setting: ``"auto"`` (all pairs while M <= `AUTO_ALL_UP_TO`, else `AUTO_K` per UAV),
``"all"``, or an integer K in [1, M] (K = M: all pairs). Pairs not searched are marked
(`fdsjax.PairsSolution.searched` False, rung -1) and never feasible; see `fdsjax._pairs`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["AUTO_ALL_UP_TO", "AUTO_K", "candidates_per_uav", "candidate_pairs"]

#: ``"auto"`` searches every pair while the scenario has at most this many mission points.
AUTO_ALL_UP_TO = 16
#: ``"auto"``'s K beyond that (chosen by measurement: README, "Candidate pairs").
AUTO_K = 12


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


def candidate_pairs(starts, targets, k: int) -> np.ndarray:
    """``[N, K]`` int32: UAV i's candidate mission points, ascending by index.

    Its K nearest by straight-line 3D distance (float64; ties to the lower index), with
    its pair of the distance-only optimal assignment (scipy's ``linear_sum_assignment`` on
    those distances) replacing the K-th nearest when not already among them.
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
    for i, j in zip(rows, cols):
        if j not in near[i]:
            near[i, k - 1] = j  # the K-th nearest gives way
    return np.sort(near, axis=1).astype(np.int32)
