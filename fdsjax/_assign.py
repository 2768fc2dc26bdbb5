"""The cooperative assignment: which UAV strikes which mission point, and when (Section 3.2).

Given the best path of every UAV–mission-point pair (its flown length, trajectory samples and
whether it is threat-free and flyable), the assignment picks a permutation ``perm``
(``perm[i]`` = the mission point of UAV ``i``, Eq. 12: every UAV strikes one point and every
point is struck once, ``N = M``) minimising Eq. (11)::

    total = mu * distance + lam * time + tau * penalty
    distance = sum_i d(i, perm_i)                         (flight distance cost)
    time     = max_i t_i,  t_i = d(i, perm_i) / v_i       (Eq. 17's T_max: flight time only)
    penalty  = violation * (number of violated constraints)

Speeds and waits are not searched: :func:`schedule` decides them from ``perm`` by a fixed
rule (documented there) that is optimal for the time term whenever the order constraints can
all be met. The constraints are counted per UAV, per order pair and per UAV pair:

====  ==============  ===================================================  ==================
C     name            violated when                                        counted
====  ==============  ===================================================  ==================
C1    ``max_range``   ``d(i, perm_i) > D_i`` (Eq. 13-14)                   per UAV
C2    ``speed``       ``v_i < vmin_i`` or ``v_i > vmax_i`` (Eq. 15-16)     per UAV
C3    ``max_time``    ``t_i > T_time_i`` (Eq. 17-18)                       per UAV
C4    ``payload``     ``need_{perm_i} > capacity_i`` (Eq. 19-20)           per UAV
C5    ``order``       ``arrival_a >= arrival_b`` for a pair (a, b) (21-22)  per order pair
C6    ``wait``        ``w_i < wmin_i`` or ``w_i > wmax_i`` (Eq. 23-24)     per UAV
C7    ``path``        the assigned pair's path is not ok (threat, terrain  per UAV
                      or turn limit; from the path planning)
C8    ``separation``  two UAVs closer than ``min_sep`` while both airborne  per UAV pair
====  ==============  ===================================================  ==================

Readings of the paper fixed here (listed in ``configs/README.md``):

- the time term and C3 use the flight time ``d / v`` only, not the wait before departure
  (Eq. 17 prints ``T_max = max d / v``); the arrival at the mission point is ``w + d / v``;
- Eq. (16) prints both "``V_min <= V <= V_max``: 0" and "``V_max <= V``: 1000"; we read the
  bounds as allowed (a violation is strictly outside ``[vmin, vmax]``), else flying at
  ``vmax`` would always be penalised. C2 and C6 cannot happen with :func:`schedule`; they are
  computed all the same so that any other timing is scored by the same rules;
- Eq. (23)-(24) bound the wait by ``T_max(i)``; we read it as a per-UAV window
  ``[wmin_i, wmax_i]`` (the scenario's ``wait = [min, max]``);
- Eq. (21)-(22) order is strict: ``arrival_a < arrival_b``. The schedule aims for
  ``arrival_a + order_margin <= arrival_b`` (``order_margin`` = 1e-3 h by default) so that a
  met constraint is met by a margin that rounding cannot undo;
- separation (C8, not in the paper's list, implied by "conflicts between UAVs" in Eq. 11's
  ``c_l``): a UAV is airborne from its departure ``w_i`` to its arrival, inclusive; on the
  ground before departure it does not count, and after its strike it is gone. A UAV covers
  the fraction ``(tau - w_i) / t_i`` of its trajectory's arc length by time ``tau`` (constant
  speed). Positions are taken at ``n_time`` instants spanning ``[min_i w_i, max_i
  arrival_i]`` plus every departure and arrival instant (so "airborne" is constant between
  two instants); between two instants the relative motion of a pair is taken as linear and
  its closest point of approach is found exactly. This is exact while both fly straight
  between two instants; it can miss a dip of the distance caused by a turn inside one
  interval (error ~ turn curvature x step^2). An overlap of zero duration (one UAV striking
  at the very instant another departs) counts: both are airborne at that instant. One
  violation per UAV pair.
"""

from __future__ import annotations

import functools
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from ._coding import codes_from_permutation, correct_permutation
from ._de import Problem, solve
from ._de.base import AbstractSolver, Info, State

__all__ = [
    "EXACT_MAX_N",
    "UAV_CONSTRAINTS",
    "AssignProblem",
    "AssignResult",
    "Schedule",
    "Violations",
    "code_bounds",
    "evaluate_assignment",
    "exact_assignment",
    "list_violations",
    "schedule",
    "solve_assignment",
]

#: Order of the rows of :attr:`Violations.uav_violated` (the per-UAV constraints).
UAV_CONSTRAINTS = ("max_range", "speed", "max_time", "payload", "wait", "path")
#: Largest team :func:`exact_assignment` enumerates (8! = 40320 permutations).
EXACT_MAX_N = 8


def _float(x) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _bool(x) -> Array:
    return jnp.asarray(x, dtype=bool)


def _order(x) -> Array:
    return jnp.asarray(x, dtype=jnp.int32).reshape(-1, 2)


def _concrete(x) -> np.ndarray | None:
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


class AssignProblem(eqx.Module):
    """Everything the assignment needs, built from the per-pair path planning (N = M).

    Attributes:
        length: ``[N, M]`` flown length ``d(i, j)`` of UAV ``i``'s best path to mission point
            ``j`` (length unit); finite.
        path_ok: ``[N, M]`` that path is threat-free, above the terrain, within the turn limit.
        traj: ``[N, M, S, 3]`` that path's flown trajectory samples, start to mission point.
        arclen: ``[N, M, S]`` cumulative arc length along ``traj`` (``0 ... length``),
            non-decreasing. A UAV covers the fraction ``(tau - w) / t`` of ``arclen[-1]`` by
            time ``tau`` (= ``v (tau - w)`` when ``arclen[-1] == length``).
        vmin, vmax: ``[N]`` speed range (Eq. 15-16), length unit per hour, ``0 < vmin <= vmax``.
        wmin, wmax: ``[N]`` allowed wait before departure (Eq. 23-24), hours,
            ``0 <= wmin <= wmax``.
        max_range: ``[N]`` ``D_i`` (Eq. 13-14).
        max_time: ``[N]`` ``T_time_i`` (Eq. 17-18), hours.
        capacity: ``[N]`` payload ``U_missile_i`` UAV ``i`` carries (Eq. 19-20).
        need: ``[M]`` payload mission point ``j`` needs.
        order: ``[O, 2]`` pairs ``(a, b)``: mission point ``a`` must be struck before ``b``
            (Eq. 21-22); ``O`` may be 0.
        min_sep: minimum separation between two airborne UAVs (length unit); 0 disables C8.
        mu, lam, tau: Eq. (11) weights of distance, time and penalty.
        violation: the penalty of one violated constraint (1000 in Eq. 14-24).
        order_margin: the schedule's safety margin for a strict order constraint, hours.
        n_time: instants of the separation grid (static).
    """

    length: Float[Array, "N M"] = eqx.field(converter=_float)
    path_ok: Bool[Array, "N M"] = eqx.field(converter=_bool)
    traj: Float[Array, "N M S 3"] = eqx.field(converter=_float)
    arclen: Float[Array, "N M S"] = eqx.field(converter=_float)
    vmin: Float[Array, " N"] = eqx.field(converter=_float)
    vmax: Float[Array, " N"] = eqx.field(converter=_float)
    wmin: Float[Array, " N"] = eqx.field(converter=_float)
    wmax: Float[Array, " N"] = eqx.field(converter=_float)
    max_range: Float[Array, " N"] = eqx.field(converter=_float)
    max_time: Float[Array, " N"] = eqx.field(converter=_float)
    capacity: Float[Array, " N"] = eqx.field(converter=_float)
    need: Float[Array, " M"] = eqx.field(converter=_float)
    order: Int[Array, "O 2"] = eqx.field(converter=_order, default=())
    min_sep: Float[Array, ""] = eqx.field(converter=_float, default=0.0)
    mu: Float[Array, ""] = eqx.field(converter=_float, default=1.0)
    lam: Float[Array, ""] = eqx.field(converter=_float, default=1.0)
    tau: Float[Array, ""] = eqx.field(converter=_float, default=1.0)
    violation: Float[Array, ""] = eqx.field(converter=_float, default=1000.0)
    order_margin: Float[Array, ""] = eqx.field(converter=_float, default=1e-3)
    n_time: int = eqx.field(static=True, default=128)

    @property
    def n(self) -> int:
        """Number of UAVs (= mission points)."""
        return self.length.shape[-2]

    def __check_init__(self):
        if self.length.ndim != 2:
            raise ValueError(f"length must have shape [N, M], got {self.length.shape}")
        n, m = self.length.shape
        if n != m:
            raise ValueError(
                f"length must be square (Eq. 12 needs as many UAVs as mission points), got "
                f"N={n} UAVs and M={m} mission points"
            )
        if n < 1:
            raise ValueError("length must have at least one UAV and one mission point")
        if isinstance(self.n_time, bool) or not isinstance(self.n_time, (int, np.integer)):
            raise ValueError(f"n_time must be an int, got {self.n_time!r}")
        if self.n_time < 2:
            raise ValueError(f"n_time must be >= 2, got {self.n_time}")
        shapes = {
            "path_ok": (n, m),
            "need": (m,),
            "min_sep": (),
            "mu": (),
            "lam": (),
            "tau": (),
            "violation": (),
            "order_margin": (),
        }
        for name in ("vmin", "vmax", "wmin", "wmax", "max_range", "max_time", "capacity"):
            shapes[name] = (n,)
        for name, shape in shapes.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"{name} must have shape {list(shape)}, got {list(got)}")
        if self.traj.ndim != 4 or self.traj.shape[:2] != (n, m) or self.traj.shape[3] != 3:
            raise ValueError(f"traj must have shape [N={n}, M={m}, S, 3], got {self.traj.shape}")
        s = self.traj.shape[2]
        if s < 2:
            raise ValueError(f"traj needs at least 2 samples per path, got S={s}")
        if self.arclen.shape != (n, m, s):
            raise ValueError(f"arclen must have shape [{n}, {m}, {s}], got {self.arclen.shape}")
        self._check_values(n)

    def _check_values(self, n: int) -> None:
        vals = {
            k: _concrete(getattr(self, k))
            for k in (
                "length",
                "traj",
                "arclen",
                "vmin",
                "vmax",
                "wmin",
                "wmax",
                "max_range",
                "max_time",
                "capacity",
                "need",
                "order",
                "min_sep",
                "mu",
                "lam",
                "tau",
                "violation",
                "order_margin",
            )
        }
        if any(v is None for v in vals.values()):  # traced (built inside jit/vmap)
            return
        for k, v in vals.items():
            if k != "order" and not np.all(np.isfinite(v)):
                raise ValueError(f"{k} must be finite (mark an impossible pair by path_ok)")
        for k in ("length", "max_range", "max_time", "min_sep", "order_margin", "violation"):
            if np.any(vals[k] < 0):
                raise ValueError(f"{k} must be >= 0, got {vals[k].tolist()}")
        if np.any(vals["vmin"] <= 0):
            raise ValueError(f"vmin must be > 0, got {vals['vmin'].tolist()}")
        if np.any(vals["vmin"] > vals["vmax"]):
            i = int(np.argmax(vals["vmin"] > vals["vmax"]))
            raise ValueError(f"vmin must be <= vmax, but not for UAV {i}")
        if np.any(vals["wmin"] < 0) or np.any(vals["wmin"] > vals["wmax"]):
            raise ValueError(
                f"wait window must satisfy 0 <= wmin <= wmax, got wmin={vals['wmin'].tolist()}, "
                f"wmax={vals['wmax'].tolist()}"
            )
        if np.any(np.diff(vals["arclen"], axis=-1) < 0):
            raise ValueError("arclen must be non-decreasing along each path")
        order = vals["order"]
        if order.size and (np.any(order < 0) or np.any(order >= n)):
            raise ValueError(
                f"order entries must be mission points in [0, {n}), got {order.tolist()}"
            )
        if order.size and np.any(order[:, 0] == order[:, 1]):
            raise ValueError(
                f"order pairs must name two different mission points, got {order.tolist()}"
            )


class Schedule(eqx.Module):
    """The timing :func:`schedule` decides for one assignment (all ``[N]``, per UAV)."""

    speed: Float[Array, " N"]
    wait: Float[Array, " N"]
    flight_time: Float[Array, " N"]
    arrival: Float[Array, " N"]


class Violations(eqx.Module):
    """Which constraint is violated where, with the value and the allowed bounds.

    Attributes:
        uav_violated: ``[6, N]``; row ``k`` is constraint :data:`UAV_CONSTRAINTS` ``[k]``
            (max_range, speed, max_time, payload, wait, path) for each UAV.
        uav_value: ``[6, N]`` the constrained value: flown length, speed, flight time,
            payload needed, wait, and ``1 - path_ok`` (1 = the path is not ok).
        uav_lower, uav_upper: ``[6, N]`` the allowed interval of each value (a violation is
            strictly outside it): ``[0, D_i]``, ``[vmin_i, vmax_i]``, ``[0, T_time_i]``,
            ``[0, capacity_i]``, ``[wmin_i, wmax_i]``, ``[0, 0]``.
        order_violated: ``[O]`` order pair ``(a, b)`` has ``arrival(a) >= arrival(b)``.
        order_before: ``[O]`` arrival time at mission point ``a`` (must be earlier).
        order_after: ``[O]`` arrival time at mission point ``b``.
        pair_violated: ``[N, N]`` symmetric, false on the diagonal: UAVs ``i`` and ``j`` come
            closer than ``min_sep`` while both airborne.
        pair_distance: ``[N, N]`` their smallest distance while both airborne on the grid
            (+inf when never both airborne, and on the diagonal).
        pair_time: ``[N, N]`` the instant of that closest approach (hours; meaningless where
            ``pair_distance`` is inf).
    """

    uav_violated: Bool[Array, "6 N"]
    uav_value: Float[Array, "6 N"]
    uav_lower: Float[Array, "6 N"]
    uav_upper: Float[Array, "6 N"]
    order_violated: Bool[Array, " O"]
    order_before: Float[Array, " O"]
    order_after: Float[Array, " O"]
    pair_violated: Bool[Array, "N N"]
    pair_distance: Float[Array, "N N"]
    pair_time: Float[Array, "N N"]

    def count(self) -> Int[Array, ""]:
        """The number of violated constraints (each UAV pair once)."""
        return (
            jnp.sum(self.uav_violated, dtype=jnp.int32)
            + jnp.sum(self.order_violated, dtype=jnp.int32)
            + jnp.sum(jnp.triu(self.pair_violated, 1), dtype=jnp.int32)
        )


class AssignResult(eqx.Module):
    """One assignment, its timing and its Eq. (11) breakdown.

    Attributes:
        perm: ``[N]`` mission point of each UAV.
        speed, wait, flight_time, arrival: ``[N]`` the timing of :func:`schedule`
            (``arrival = wait + flight_time``, ``flight_time = d / speed``).
        total: Eq. (11), ``mu * distance + lam * time + tau * penalty``.
        distance: ``sum_i d(i, perm_i)`` (unweighted).
        time: ``max_i flight_time_i`` (unweighted).
        penalty: ``violation * n_violations`` (before the weight ``tau``).
        n_violations: number of violated constraints.
        violations: the :class:`Violations` record.
        min_separation: smallest distance between two airborne UAVs (inf if never two).
    """

    perm: Int[Array, " N"]
    speed: Float[Array, " N"]
    wait: Float[Array, " N"]
    flight_time: Float[Array, " N"]
    arrival: Float[Array, " N"]
    total: Float[Array, ""]
    distance: Float[Array, ""]
    time: Float[Array, ""]
    penalty: Float[Array, ""]
    n_violations: Int[Array, ""]
    violations: Violations
    min_separation: Float[Array, ""]


# --------------------------------------------------------------------------- timing


def schedule(problem: AssignProblem, perm: Int[Array, " N"]) -> Schedule:
    """The speeds and waits of an assignment: the fixed timing rule (Eq. 15-16, 21-24).

    The rule, per UAV ``i`` flying ``d = d(i, perm_i)``:

    1. earliest arrival ``E_i = wmin_i + d / vmax_i`` (leave as early as allowed, fly flat out);
       latest arrival ``L_i = wmax_i + t_cap_i`` with ``t_cap_i = max(d / vmax_i,
       min(d / vmin_i, T_time_i))``: the longest flight the speed range allows without
       breaking the flight-time limit C3 (unless even ``vmax`` breaks it);
    2. arrivals ``A`` start at ``E`` and are relaxed over the order pairs (Jacobi passes, as
       many as the longest chain can need, ``min(O, N - 1)``): the UAV striking ``b`` in a pair
       ``(a, b)`` is pushed to ``A_a + order_margin`` when that is ``<= L_b``; a pair that
       cannot be met is left violated and does not delay ``b``::

           A_b = max(E_b, max{A_a + margin : (a, b) in order, A_a + margin <= L_b});

    3. a delay ``A_i - E_i`` is taken first as extra wait (up to ``wmax_i``), the rest by
       flying slower: ``w_i = wmin_i + min(delay, wmax_i - wmin_i)``, ``t_i = A_i - w_i``,
       ``v_i = d / t_i`` (``vmax_i`` when ``d = 0``).

    Optimality: whenever some speeds and waits inside the windows (and within ``t_cap``) meet
    every order pair, the rule meets them all and gives every UAV its earliest possible arrival
    (by induction along a topological order, ``A`` is the least feasible schedule), and for a
    given arrival its shortest possible flight time ``max(d / vmax, A - wmax)``; so it
    minimises ``max_i t_i`` (Eq. 11's time term) and also the latest arrival. When some pairs
    cannot all be met, the rule is a greedy heuristic (meet each pair, in topological order,
    if the earlier strikes allow it) and need not minimise the number of violated pairs. The
    rule ignores separation (C8): only the choice of ``perm`` can avoid a conflict. With a
    cycle in ``order`` (no schedule exists) the result is finite but arbitrary.

    Args:
        problem: the assignment problem.
        perm: ``[N]`` a permutation (mission point of each UAV).

    Returns:
        the :class:`Schedule`; every speed in ``[vmin, vmax]``, every wait in
        ``[wmin, wmax]``.
    """
    p = problem
    n = p.n
    d = p.length[jnp.arange(n), perm]
    positive = d > 0
    t_fast = d / p.vmax
    t_cap = jnp.maximum(t_fast, jnp.minimum(d / p.vmin, p.max_time))
    earliest = p.wmin + t_fast
    latest = p.wmax + t_cap
    n_order = p.order.shape[0]
    arrival = earliest
    if n_order:
        owner = jnp.argsort(perm)  # owner[j]: the UAV that strikes mission point j
        ua, ub = owner[p.order[:, 0]], owner[p.order[:, 1]]

        def relax(_, a):
            want = a[ua] + p.order_margin
            push = jnp.where(want <= latest[ub], want, -jnp.inf)
            return jnp.maximum(earliest, jnp.full_like(a, -jnp.inf).at[ub].max(push))

        arrival = jax.lax.fori_loop(0, min(n_order, n - 1), relax, arrival)
    delay = arrival - earliest
    wait = jnp.minimum(p.wmin + jnp.minimum(delay, p.wmax - p.wmin), p.wmax)  # rounding
    t = t_fast + (delay - (wait - p.wmin))
    # Rounding may put d / t a hair outside the range; the range is the constraint.
    speed = jnp.where(positive, jnp.clip(d / jnp.where(positive, t, 1), p.vmin, p.vmax), p.vmax)
    flight_time = jnp.where(positive, d / speed, 0)
    return Schedule(speed=speed, wait=wait, flight_time=flight_time, arrival=wait + flight_time)


# --------------------------------------------------------------------------- evaluation


def _point_at(s, arc, pts):
    """Linear interpolation of the polyline ``pts`` ([S, 3]) at arc length ``s``."""
    n_s = arc.shape[0]
    k = jnp.clip(jnp.searchsorted(arc, s, side="right") - 1, 0, n_s - 2)
    x0, x1 = arc[k], arc[k + 1]
    gap = x1 - x0
    f = jnp.where(gap > 0, jnp.clip((s - x0) / jnp.where(gap > 0, gap, 1), 0, 1), 0)
    return pts[k] + f * (pts[k + 1] - pts[k])


def _separation(problem: AssignProblem, perm, sched: Schedule):
    """C8: pairwise closest approach of airborne UAVs (see the module docstring)."""
    p = problem
    n = p.n
    rows = jnp.arange(n)
    arc = p.arclen[rows, perm]  # [N, S]
    pts = p.traj[rows, perm]  # [N, S, 3]
    uniform = jnp.linspace(jnp.min(sched.wait), jnp.max(sched.arrival), p.n_time)
    # With every departure and arrival on the grid, "airborne" is constant between instants.
    grid = jnp.sort(jnp.concatenate([uniform, sched.wait, sched.arrival]))  # [T]
    ft = sched.flight_time
    frac = (grid[:, None] - sched.wait) / jnp.where(ft > 0, ft, 1)  # [T, N]
    frac = jnp.clip(jnp.where(ft > 0, frac, 1), 0, 1)
    pos = jax.vmap(jax.vmap(_point_at), in_axes=(0, None, None))(frac * arc[:, -1], arc, pts)
    airborne = (grid[:, None] >= sched.wait) & (grid[:, None] <= sched.arrival)  # [T, N]
    both = airborne[:, :, None] & airborne[:, None, :] & ~jnp.eye(n, dtype=bool)  # [T, N, N]
    both = both[:-1] & both[1:]  # both airborne over the whole interval
    # Coordinate-major layout ([3, T, N, N]): several times faster on CPU than [..., 3].
    xyz = jnp.moveaxis(pos, -1, 0)
    r = xyz[:, :, :, None] - xyz[:, :, None, :]  # relative positions
    # Between two instants the relative motion is taken as linear (exact on straight legs):
    # the closest point of approach of r0 + s dr, s in [0, 1].
    r0, dr = r[:, :-1], r[:, 1:] - r[:, :-1]
    dd = jnp.sum(dr * dr, axis=0)
    s = jnp.clip(-jnp.sum(r0 * dr, axis=0) / jnp.where(dd > 0, dd, 1), 0, 1)
    gap = r0 + s * dr
    sq = jnp.where(both, jnp.sum(gap * gap, axis=0), jnp.inf)  # [T - 1, N, N]
    k = jnp.argmin(sq, axis=0)
    dist = jnp.sqrt(jnp.take_along_axis(sq, k[None], 0)[0])
    when = grid[:-1, None, None] + s * (grid[1:] - grid[:-1])[:, None, None]
    time = jnp.take_along_axis(when, k[None], 0)[0]
    return dist < p.min_sep, dist, time


def _given_timing(problem: AssignProblem, perm, speed, wait) -> Schedule:
    d = problem.length[jnp.arange(problem.n), perm]
    ft = jnp.where(d > 0, d / jnp.where(d > 0, speed, 1), 0)
    return Schedule(speed=speed, wait=wait, flight_time=ft, arrival=wait + ft)


def _evaluate(
    problem: AssignProblem, perm: Int[Array, " N"], speed=None, wait=None
) -> AssignResult:
    p = problem
    n = p.n
    perm = jnp.asarray(perm, jnp.int32)
    rows = jnp.arange(n)
    if speed is None:
        sched = schedule(p, perm)
    else:
        sched = _given_timing(p, perm, _float(speed), _float(wait))
    d = p.length[rows, perm]
    need = p.need[perm]
    zeros = jnp.zeros_like(d)
    value = jnp.stack(
        [
            d,
            sched.speed,
            sched.flight_time,
            need,
            sched.wait,
            (~p.path_ok[rows, perm]).astype(d.dtype),
        ]
    )
    lower = jnp.stack([zeros, p.vmin, zeros, zeros, p.wmin, zeros])
    upper = jnp.stack([p.max_range, p.vmax, p.max_time, p.capacity, p.wmax, zeros])
    # Range, flight time and payload are upper limits only (Eq. 14, 18, 20); speed and wait
    # are windows (Eq. 16, 24).
    window = jnp.array([False, True, False, False, True, False])[:, None]
    uav_violated = (value > upper) | (window & (value < lower))
    if p.order.shape[0]:
        owner = jnp.argsort(perm)
        before = sched.arrival[owner[p.order[:, 0]]]
        after = sched.arrival[owner[p.order[:, 1]]]
    else:
        before = after = jnp.zeros((0,), d.dtype)
    pair_violated, pair_distance, pair_time = _separation(p, perm, sched)
    viol = Violations(
        uav_violated=uav_violated,
        uav_value=value,
        uav_lower=lower,
        uav_upper=upper,
        order_violated=before >= after,  # Eq. (22): strict order
        order_before=before,
        order_after=after,
        pair_violated=pair_violated,
        pair_distance=pair_distance,
        pair_time=pair_time,
    )
    count = viol.count()
    distance = jnp.sum(d)
    time = jnp.max(sched.flight_time)
    penalty = p.violation * count
    return AssignResult(
        perm=perm,
        speed=sched.speed,
        wait=sched.wait,
        flight_time=sched.flight_time,
        arrival=sched.arrival,
        total=p.mu * distance + p.lam * time + p.tau * penalty,
        distance=distance,
        time=time,
        penalty=penalty,
        n_violations=count,
        violations=viol,
        min_separation=jnp.min(pair_distance),
    )


_evaluate_jit = eqx.filter_jit(_evaluate)


def _check_perm(perm, n: int) -> None:
    shape = jnp.shape(perm)
    if shape != (n,):
        raise ValueError(f"perm must have shape [{n}], got {list(shape)}")
    v = _concrete(perm)
    if v is not None and sorted(v.tolist()) != list(range(n)):
        raise ValueError(f"perm must be a permutation of 0..{n - 1}, got {v.tolist()}")


def evaluate_assignment(
    problem: AssignProblem,
    perm: Int[Array, " N"],
    *,
    speed: Float[Array, " N"] | None = None,
    wait: Float[Array, " N"] | None = None,
) -> AssignResult:
    """Score one assignment by Eq. (11) with constraints Eq. (12)-(24) and separation.

    Jit-compiled; ``jax.vmap`` over ``perm`` (or over problems) works. A concrete ``perm``
    is checked to be a permutation; a traced one must be (the DE path guarantees it).

    Args:
        problem: the :class:`AssignProblem`.
        perm: ``[N]`` ints, ``perm[i]`` = mission point of UAV ``i``.
        speed, wait: ``[N]`` an explicit timing to score instead of :func:`schedule`'s
            (both or neither; speeds > 0). Used to check a timing from elsewhere by the
            same rules (C2 and C6 can only be violated this way).

    Returns:
        the :class:`AssignResult` (timing, the Eq. 11 breakdown, violations).
    """
    if not isinstance(problem, AssignProblem):
        raise ValueError(f"problem must be an AssignProblem, got {type(problem).__name__}")
    n = problem.n
    _check_perm(perm, n)
    if (speed is None) != (wait is None):
        raise ValueError("speed and wait must be given together (or neither)")
    if speed is None:
        return _evaluate_jit(problem, perm)
    for name, x in (("speed", speed), ("wait", wait)):
        if jnp.shape(x) != (n,):
            raise ValueError(f"{name} must have shape [{n}], got {list(jnp.shape(x))}")
        v = _concrete(x)
        if v is not None and not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite, got {v.tolist()}")
    v = _concrete(speed)
    if v is not None and np.any(v <= 0):
        raise ValueError(f"speed must be > 0, got {v.tolist()}")
    return _evaluate_jit(problem, perm, speed, wait)


# --------------------------------------------------------------------------- DE search


def code_bounds(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The DE box of the real codes of an ``n``-permutation: ``[-0.5, n - 0.5]`` per gene.

    :func:`~fdsjax._coding.correct_permutation` rounds to the nearest integer, so this box
    gives each of the ``n`` values a cell of the same width (``[0, n - 1]`` would give the two
    end values half-width cells); the corrected codes (integers) lie inside it.
    """
    return np.full(n, -0.5), np.full(n, n - 0.5)


def _fitness(x, problem: AssignProblem):
    # Module-level so that Problem.fn keeps its identity between calls (no recompiling).
    return _evaluate(problem, correct_permutation(x, problem.n)).total


def _write_back(state: State, n: int) -> State:
    """Rule 2: replace every individual's codes by the codes of its corrected permutation."""
    fix = jax.vmap(lambda x: codes_from_permutation(correct_permutation(x, n)).astype(x.dtype))
    return eqx.tree_at(
        lambda s: (s.population, s.best_x),
        state,
        (fix(state.population), fix(state.best_x[None])[0]),
    )


class _RuleTwo(AbstractSolver):
    """Wraps a solver so that the corrected codes are written back after every generation.

    The fitness of an individual depends only on its corrected permutation, and correcting a
    corrected individual gives the same permutation, so the stored fitness stays exact.
    """

    inner: AbstractSolver
    n: int = eqx.field(static=True)

    @property
    def population(self) -> int:
        return self.inner.population

    def init(self, key: PRNGKeyArray, problem: Problem) -> State:
        return _write_back(self.inner.init(key, problem), self.n)

    def step(self, key: PRNGKeyArray, state: State, problem: Problem) -> tuple[State, Info]:
        state, info = self.inner.step(key, state, problem)
        return _write_back(state, self.n), info


@functools.cache
def _moves(n: int) -> np.ndarray:
    """Index maps of every swap of two positions and every rotation of three, ``[K, n]``.

    A move ``sigma`` turns ``perm`` into ``perm[sigma]``. ``K = C(n, 2) + 2 C(n, 3)``.
    """
    moves = []
    for i, j in itertools.combinations(range(n), 2):
        s = list(range(n))
        s[i], s[j] = j, i
        moves.append(s)
    for i, j, k in itertools.combinations(range(n), 3):
        for a, b, c in ((j, k, i), (k, i, j)):
            s = list(range(n))
            s[i], s[j], s[k] = a, b, c
            moves.append(s)
    table = np.array(moves, dtype=np.int32).reshape(-1, n)
    table.setflags(write=False)
    return table


def _polish(problem: AssignProblem, perm, rounds: int, chunk: int = 128):
    """Best-improvement local search over swaps and 3-rotations, at most ``rounds`` moves."""
    moves = jnp.asarray(_moves(problem.n))

    def total(q):
        return _evaluate(problem, q).total

    def cond(c):
        k, _, _, improved = c
        return (k < rounds) & improved

    def body(c):
        k, q, f, _ = c
        cand = q[moves]
        totals = jax.lax.map(total, cand, batch_size=min(chunk, moves.shape[0]))
        i = jnp.argmin(totals)
        better = totals[i] < f
        return k + 1, jnp.where(better, cand[i], q), jnp.where(better, totals[i], f), better

    init = (jnp.array(0), perm, total(perm), jnp.array(True))
    return jax.lax.while_loop(cond, body, init)[1]


@functools.partial(eqx.filter_jit)
def _finish(problem: AssignProblem, best_x, polish: int):
    perm = correct_permutation(best_x, problem.n)
    if polish:
        perm = _polish(problem, perm, polish)
    return _evaluate(problem, perm)


def solve_assignment(
    problem: AssignProblem,
    solver: AbstractSolver,
    *,
    key: PRNGKeyArray,
    generations: int,
    write_back: bool = True,
    polish: int = 0,
) -> tuple[AssignResult, Float[Array, " G"]]:
    """Search the assignment with a DE solver over real codes (Section 4.2, Rules 1-2).

    Each individual is ``N`` real codes in ``[-0.5, N - 0.5]`` (:func:`code_bounds`); its
    fitness is Eq. (11) of the permutation ``correct_permutation(codes)`` (Rule 1). With
    ``write_back`` (Rule 2), after initialisation and after every generation the
    population's codes are replaced by the codes of their corrected permutations, so invalid
    codes no longer take part in the mutation (the DE API has no write-back hook; a thin
    solver wrapper does it between generations). The best individual, decoded, is the result.

    ``polish > 0`` (not in the paper) then improves that permutation by local search: up to
    ``polish`` best-improvement moves, each over every swap of two UAVs' mission points and
    every rotation of three (``C(N, 2) + 2 C(N, 3)`` evaluations per move), stopping when no
    move improves Eq. (11). On random constrained 8 x 8 instances this takes ADEA (NP 40,
    100 generations) from about 86 % to about 99 % of runs reaching the enumerated optimum.

    ``jax.vmap`` over ``key`` (or over solver hyperparameters, or problems) runs several
    searches at once.

    Args:
        problem: the :class:`AssignProblem`.
        solver: a DE solver (``ADEA``, ``DE``) from :mod:`fdsjax._de`.
        key: a PRNG key.
        generations: number of generations ``G >= 1``.
        write_back: apply Rule 2 (default ``True``).
        polish: maximum number of local-search moves after the DE (default 0: the paper's
            method alone).

    Returns:
        ``(result, history)``: the :class:`AssignResult` of the best permutation found and
        the DE's best Eq. (11) total after each generation, ``[G]`` (before any polish, so
        ``result.total <= history[-1]``).
    """
    if not isinstance(problem, AssignProblem):
        raise ValueError(f"problem must be an AssignProblem, got {type(problem).__name__}")
    if not isinstance(solver, AbstractSolver):
        raise ValueError(f"solver must be an AbstractSolver, got {type(solver).__name__}")
    if isinstance(polish, bool) or not isinstance(polish, (int, np.integer)) or polish < 0:
        raise ValueError(f"polish must be an int >= 0, got {polish!r}")
    n = problem.n
    if n < 2:  # one UAV, one mission point: nothing to search
        if (
            isinstance(generations, bool)
            or not isinstance(generations, (int, np.integer))
            or generations < 1
        ):
            raise ValueError(f"generations must be an int >= 1, got {generations!r}")
        result = evaluate_assignment(problem, jnp.zeros(1, jnp.int32))
        return result, jnp.full(int(generations), result.total)
    lower, upper = code_bounds(n)
    de_problem = Problem(_fitness, lower, upper, problem)
    run = _RuleTwo(solver, n) if write_back else solver
    sol = solve(run, de_problem, key=key, generations=generations)
    return _finish(problem, sol.best_x, int(polish)), sol.history


# --------------------------------------------------------------------------- enumeration


@functools.cache
def _permutation_table(n: int) -> np.ndarray:
    table = np.array(list(itertools.permutations(range(n))), dtype=np.int32).reshape(-1, n)
    table.setflags(write=False)
    return table


@functools.partial(eqx.filter_jit)
def _exact(problem: AssignProblem, table, chunk: int):
    totals = jax.lax.map(lambda q: _evaluate(problem, q).total, table, batch_size=chunk)
    return _evaluate(problem, table[jnp.argmin(totals)])


def exact_assignment(problem: AssignProblem, *, chunk: int = 128) -> AssignResult:
    """The optimal assignment by enumerating all ``N!`` permutations (``N <= 8``).

    Every permutation is scored by :func:`evaluate_assignment`'s rules in one jit-compiled,
    chunked batch (``lax.map`` over chunks of ``chunk`` permutations, to bound memory); ties
    go to the first permutation in lexicographic order.

    Args:
        problem: the :class:`AssignProblem`, ``N <= 8``.
        chunk: permutations evaluated at once (memory ~ ``chunk * n_time * N^2`` floats).

    Returns:
        the :class:`AssignResult` of the optimal permutation.

    Raises:
        ValueError: ``N > 8`` (``N!`` is too many to enumerate), or a bad ``chunk``.
    """
    if not isinstance(problem, AssignProblem):
        raise ValueError(f"problem must be an AssignProblem, got {type(problem).__name__}")
    n = problem.n
    if n > EXACT_MAX_N:
        raise ValueError(
            f"exact_assignment enumerates N! permutations and supports N <= {EXACT_MAX_N}; "
            f"got N={n} ({math.factorial(n)} permutations); use solve_assignment"
        )
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be an int >= 1, got {chunk!r}")
    table = jnp.asarray(_permutation_table(n))
    return _exact(problem, table, int(min(chunk, table.shape[0])))


# --------------------------------------------------------------------------- reporting


def list_violations(problem: AssignProblem, result: AssignResult) -> list[dict]:
    """The violations of one (unbatched) result as plain dicts, for reports and plan.json.

    Every dict has ``constraint`` (a name of :data:`UAV_CONSTRAINTS`, ``"order"`` or
    ``"separation"``), ``uav``, ``target``, ``value`` and ``limit`` (the bound it breaks):

    - per-UAV constraints: the value and the broken bound of :class:`Violations`
      (``"path"``: value 1.0 = not ok, limit 0.0);
    - ``"order"``: ``uav``/``target`` strike too early or too late: ``target`` is ``b`` of the
      pair ``(a, b)``, ``value`` its arrival, ``limit`` the arrival at ``a`` (it must be later),
      plus ``before_uav``, ``before_target`` (= ``a``) and ``pair`` (the row of ``order``);
    - ``"separation"``: ``value`` the closest approach, ``limit`` ``min_sep``, plus
      ``other_uav``, ``other_target`` and ``time`` (hours).

    Args:
        problem: the problem ``result`` was evaluated on.
        result: one :class:`AssignResult` (not batched).

    Returns:
        the list, per-UAV constraints first (in :data:`UAV_CONSTRAINTS` order), then order
        pairs, then UAV pairs.
    """
    v = jax.tree_util.tree_map(np.asarray, result.violations)
    perm = np.asarray(result.perm)
    if perm.ndim != 1 or perm.shape[0] != problem.n:
        raise ValueError(
            f"result must be one result of this problem (perm of shape [{problem.n}]), got "
            f"perm of shape {list(perm.shape)}"
        )
    owner = np.argsort(perm)
    out = []
    for k, name in enumerate(UAV_CONSTRAINTS):
        for i in np.flatnonzero(v.uav_violated[k]):
            value = float(v.uav_value[k, i])
            broken = v.uav_lower[k, i] if value < v.uav_lower[k, i] else v.uav_upper[k, i]
            out.append(
                {
                    "constraint": name,
                    "uav": int(i),
                    "target": int(perm[i]),
                    "value": value,
                    "limit": float(broken),
                }
            )
    order = np.asarray(problem.order)
    for o in np.flatnonzero(v.order_violated):
        a, b = int(order[o, 0]), int(order[o, 1])
        out.append(
            {
                "constraint": "order",
                "uav": int(owner[b]),
                "target": b,
                "value": float(v.order_after[o]),
                "limit": float(v.order_before[o]),
                "before_uav": int(owner[a]),
                "before_target": a,
                "pair": int(o),
            }
        )
    min_sep = float(problem.min_sep)
    n = perm.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            if v.pair_violated[i, j]:
                out.append(
                    {
                        "constraint": "separation",
                        "uav": i,
                        "target": int(perm[i]),
                        "value": float(v.pair_distance[i, j]),
                        "limit": min_sep,
                        "other_uav": j,
                        "other_target": int(perm[j]),
                        "time": float(v.pair_time[i, j]),
                    }
                )
    return out
