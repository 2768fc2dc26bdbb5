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
  speed). Each UAV pair is checked on its own grid: ``n_time`` instants spanning the interval
  when both are airborne, ``[max(w_i, w_j), min(arrival_i, arrival_j)]``; between two
  instants the relative motion is taken as linear and its closest point of approach is found
  exactly. This is exact while both fly straight between two instants; it can miss a dip of
  the distance caused by a turn inside one interval (error ~ turn curvature x step^2). With
  ``AssignProblem.sep_bound`` (the planner's search) each piece's value is instead a sound
  lower bound: the chord's closest approach less both UAVs' largest distance from their
  chords over the interval (:func:`_deviation`), so no dip is missed. An
  overlap of zero duration (one UAV striking at the very instant another departs) counts:
  both are airborne at that instant. One violation per UAV pair. A pair's result depends on
  the two UAVs alone, so a move of two or three UAVs changes only their rows of the
  separation matrix (:func:`improve_assignment` re-scores moves that way).
"""

from __future__ import annotations

import functools
import itertools
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from ._coding import codes_from_permutation, correct_permutation
from ._de import Problem, solve
from ._de.base import AbstractSolver, Info, State, evaluate, random_words, stable_ranks
from ._xla import clip, host_put, where

__all__ = [
    "EXACT_MAX_N",
    "UAV_CONSTRAINTS",
    "AssignProblem",
    "AssignResult",
    "MethodScore",
    "Schedule",
    "Violations",
    "assignment_seed",
    "code_bounds",
    "decode",
    "evaluate_assignment",
    "exact_assignment",
    "improve_assignment",
    "list_violations",
    "schedule",
    "solve_assignment",
]

#: Order of the rows of :attr:`Violations.uav_violated` (the per-UAV constraints).
UAV_CONSTRAINTS = ("max_range", "speed", "max_time", "payload", "wait", "path")
#: Largest team :func:`exact_assignment` enumerates (8! = 40320 permutations).
EXACT_MAX_N = 8


# The converters of host values compile nothing (`host_put`: a transfer, not a program).
def _float(x) -> Array:
    return host_put(x, jnp.result_type(float))


def _bool(x) -> Array:
    return host_put(x, bool)


def _order(x) -> Array:
    if isinstance(x, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(x, dtype=jnp.int32).reshape(-1, 2)
    return host_put(np.asarray(x, np.int32).reshape(-1, 2))


def _routes(x):
    return None if x is None else host_put(x, jnp.int32)


def _concrete(x) -> np.ndarray | None:
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _batched_map(f, xs, batch_size: int):
    """``jax.lax.map(f, xs, batch_size=batch_size)`` with one traced copy of ``f``: where the
    batches do not divide ``xs`` ([K, ...]), ``lax.map`` traces ``f`` again for the remainder;
    here ``xs`` is padded with copies of its first row to whole batches instead, and the
    padding's results dropped (each row's result is its own: the same values)."""
    k = xs.shape[0]
    pad = -k % batch_size
    if k <= batch_size or pad == 0:
        return jax.lax.map(f, xs, batch_size=batch_size)
    xp = jnp.concatenate([xs, jnp.broadcast_to(xs[:1], (pad,) + xs.shape[1:])])
    return jax.tree_util.tree_map(lambda y: y[:k], jax.lax.map(f, xp, batch_size=batch_size))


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
        routes: ``[N, K]`` or ``None`` (every pair): UAV ``i``'s pairs that have a route, the
            mission points it searched (``planner.pair_candidates``; distinct, in ``[0, M)``).
            A UAV assigned a mission point outside its row flies no route (a placeholder:
            give it ``path_ok`` False): it takes no part in separation (C8), in the search and
            in the checks alike (no separation violation is listed for it), and it counts N
            violations in Eq. (11): its path, and the N - 1 separations it cannot be judged
            for, so that no assignment trades conflicts of searched routes for a placeholder.
        n_time: instants of the separation lattice (static), see :func:`_lattice`.
        sep_bound: (static) between two instants, a sound lower bound of the closest
            approach instead of the linear relative motion's: each UAV's largest distance
            from the chord of its lattice positions over the interval (:func:`_deviation`)
            taken off the chord's closest approach, so a pair that clears ``min_sep`` by the
            bound clears it on the flown polylines (what the verifier judges) whatever the
            instants. The planner's search uses it; its check (2048 instants) does not.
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
    routes: Int[Array, "N K"] | None = eqx.field(converter=_routes, default=None)
    n_time: int = eqx.field(static=True, default=128)
    sep_bound: bool = eqx.field(static=True, default=False)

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
        if self.routes is not None and (self.routes.ndim != 2 or self.routes.shape[0] != n
                                        or not 1 <= self.routes.shape[1] <= m):
            raise ValueError(f"routes must have shape [N={n}, K] with 1 <= K <= M={m}, got "
                             f"{list(self.routes.shape)}")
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
        routes = None if self.routes is None else _concrete(self.routes)
        if routes is not None:
            srt = np.sort(routes, axis=1)
            if np.any(srt < 0) or np.any(srt >= n) or np.any(srt[:, 1:] == srt[:, :-1]):
                i = int(np.argmax(np.any(srt < 0, 1) | np.any(srt >= n, 1)
                                  | np.any(srt[:, 1:] == srt[:, :-1], 1)))
                raise ValueError(f"routes must hold distinct mission points in [0, {n}) per "
                                 f"UAV, but not for UAV {i}: {routes[i].tolist()}")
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


class MethodScore(eqx.Module):
    """What `fdsjax.plan` keeps of each assignment method's result on the search grid:
    ``perm`` [N], ``total`` (Eq. 11, `AssignResult.total`'s number) and ``n_violations``
    (:func:`_method_scores`; the plan's own assignment is the full `AssignResult` on the
    check grid)."""

    perm: Int[Array, " N"]
    total: Float[Array, ""]
    n_violations: Int[Array, ""]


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
    rule ignores separation (C8): only the choice of ``perm`` can avoid a conflict (after
    the assignment, `fdsjax._deconflict` may re-time UAVs the plan's check finds in
    conflict, an explicit timing for :func:`evaluate_assignment`). With a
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
            push = where(want <= latest[ub], want, -jnp.inf)
            return jnp.maximum(earliest, jnp.full_like(a, -jnp.inf).at[ub].max(push))

        arrival = jax.lax.fori_loop(0, min(n_order, n - 1), relax, arrival)
    speed, wait, flight_time = _timing(d, t_fast, earliest, arrival, p.vmin, p.vmax, p.wmin,
                                       p.wmax)
    return Schedule(speed=speed, wait=wait, flight_time=flight_time, arrival=wait + flight_time)


def _timing(d, t_fast, earliest, arrival, vmin, vmax, wmin, wmax):
    """Step 3 of :func:`schedule` (elementwise, broadcasting): ``(speed, wait, flight_time)``
    of UAVs flying ``d`` that arrive at ``arrival`` (``earliest = wmin + t_fast``,
    ``t_fast = d / vmax``). One expression for :func:`schedule` and :func:`_timed_table`."""
    positive = d > 0
    delay = arrival - earliest
    wait = jnp.minimum(wmin + jnp.minimum(delay, wmax - wmin), wmax)  # rounding
    t = t_fast + (delay - (wait - wmin))
    # Rounding may put d / t a hair outside the range; the range is the constraint.
    speed = where(positive, clip(d / where(positive, t, 1), vmin, vmax), vmax)
    flight_time = where(positive, d / speed, 0)
    return speed, wait, flight_time


# --------------------------------------------------------------------------- evaluation


def _route_points(arc, pts, s):
    """One polyline: ``arc`` [S] cumulative arc length, ``pts`` [S, 3]; the points at arc
    lengths ``s`` [Q] by linear interpolation, [Q, 3]."""
    n_s = arc.shape[0]
    k = clip(jnp.searchsorted(arc, s, side="right") - 1, 0, n_s - 2)
    x0, x1 = arc[k], arc[k + 1]
    gap = x1 - x0
    f = where(gap > 0, clip((s - x0) / where(gap > 0, gap, 1), 0, 1), 0)
    return pts[k] + f[:, None] * (pts[k + 1] - pts[k])


def _lattice(problem: AssignProblem, sched: Schedule) -> Array:
    """``[n_time]`` instants evenly spanning every time a UAV can be airborne.

    From the earliest allowed departure ``min wmin`` to the latest arrival any assignment can
    get from :func:`schedule`, ``max_i (wmax_i + max_j t_cap(i, j))``; so it depends on the
    problem only, not on the assignment (an explicit timing beyond it widens it).
    """
    lo, hi = _lattice_ends(problem, sched)
    return jnp.linspace(lo, hi, problem.n_time)


def _lattice_span(problem: AssignProblem):
    """The assignment-independent ends of :func:`_lattice`: ``(min wmin, max_i (wmax_i +
    max_j t_cap(i, j)))``."""
    p = problem
    d = p.length
    t_cap = jnp.maximum(d / p.vmax[:, None], jnp.minimum(d / p.vmin[:, None], p.max_time[:, None]))
    return jnp.min(p.wmin), jnp.max(p.wmax + jnp.max(t_cap, axis=1))


def _lattice_ends(problem: AssignProblem, sched: Schedule):
    """``(lo, hi)`` of :func:`_lattice` (widened by a timing beyond :func:`_lattice_span`)."""
    lo, hi = _lattice_span(problem)
    return jnp.minimum(lo, jnp.min(sched.wait)), jnp.maximum(hi, jnp.max(sched.arrival))


def _uav_points(problem: AssignProblem, perm, sched: Schedule, idx, t):
    """``[k, Q, 3]`` positions of UAVs ``idx`` ([k]) at times ``t`` ([k, Q], one row per UAV;
    on the ground before departure, at its mission point after arrival).

    :func:`_points_on`'s numbers (the same searchsorted and formulas, bit for bit), with the
    route samples read from the problem's flat ``traj`` by index: no per-call copy of every
    UAV's ``[S, 3]`` route (inside a batched evaluation, twice as fast on Experiment 2)."""
    p = problem
    m, n_s = p.length.shape[1], p.arclen.shape[-1]
    j = perm[idx]
    arc = p.arclen[idx, j]  # [k, S]
    ft = sched.flight_time[idx][:, None]
    frac = (t - sched.wait[idx][:, None]) / where(ft > 0, ft, 1)
    frac = clip(where(ft > 0, frac, 1), 0, 1)
    s = frac * arc[:, -1:]
    k = clip(jax.vmap(lambda a, x: jnp.searchsorted(a, x, side="right"))(arc, s) - 1,
                 0, n_s - 2)
    x0 = jnp.take_along_axis(arc, k, axis=1)
    x1 = jnp.take_along_axis(arc, k + 1, axis=1)
    gap = x1 - x0
    f = where(gap > 0, clip((s - x0) / where(gap > 0, gap, 1), 0, 1), 0)
    at = ((idx * m + j) * n_s)[:, None] + k  # [k, Q] rows of the flat samples
    flat = p.traj.reshape(-1, 3)
    p0, p1 = flat[at], flat[at + 1]
    return p0 + f[..., None] * (p1 - p0)


def _points_on(arc, pts, wait, flight_time, t):
    """``[k, Q, 3]`` positions at times ``t`` ([k, Q]) of ``k`` UAVs flying the routes ``arc``
    ([k, S] cumulative arc length), ``pts`` ([k, S, 3]), leaving at ``wait`` ([k]) for a flight of
    ``flight_time`` ([k]) at constant speed."""
    ft = flight_time[:, None]
    frac = (t - wait[:, None]) / where(ft > 0, ft, 1)
    frac = clip(where(ft > 0, frac, 1), 0, 1)
    return jax.vmap(_route_points)(arc, pts, frac * arc[:, -1:])


def _deviation(arc, pts, wait, flight_time, times, lat):
    """``[k, T]``: how far each of ``k`` UAVs strays from the chord of its lattice positions.

    UAV ``u`` flies the polyline ``pts[u]`` ([S, 3], cumulative arc length ``arc[u]``) at
    constant speed, leaving at ``wait[u]`` for ``flight_time[u]``; ``lat[u]`` ([T, 3]) is its
    position at the lattice ``times`` ([T], evenly spaced). Column ``t >= 1``: the largest distance over
    ``[times[t - 1], times[t]]`` between the UAV and the straight line from ``lat[u, t - 1]``
    to ``lat[u, t]`` traversed linearly in time; column 0 is 0. Exact: the position is
    piecewise linear in time with kinks at the samples (and at departure and arrival, samples
    too), so the difference from the chord is largest at a sample inside the interval.
    """
    k, nt = lat.shape[0], times.shape[0]
    end = arc[:, -1:]
    ft = flight_time[:, None]
    tb = wait[:, None] + where((ft > 0) & (end > 0), arc / where(end > 0, end, 1) * ft, 0)
    # The interval of each sample, by arithmetic on the evenly spaced lattice (a sample an
    # ulp off its interval lies at a lattice instant, where the chord meets the route).
    step = (times[-1] - times[0]) / (nt - 1)
    at = jnp.floor((tb - times[0]) / where(step > 0, step, 1)).astype(jnp.int32) + 1
    j = clip(at, 1, nt - 1)  # [k, S]
    t0, t1 = times[j - 1], times[j]
    f = clip((tb - t0) / where(t1 > t0, t1 - t0, 1), 0, 1)[..., None]
    a0 = jnp.take_along_axis(lat, (j - 1)[..., None], axis=1)
    a1 = jnp.take_along_axis(lat, j[..., None], axis=1)
    e = jnp.sqrt(jnp.sum((pts - (a0 + f * (a1 - a0))) ** 2, axis=-1))  # [k, S]
    return jnp.zeros((k, nt), e.dtype).at[jnp.arange(k)[:, None], j].max(e)


def _uav_deviation(problem: AssignProblem, perm, sched: Schedule, idx, times, lat):
    """:func:`_deviation` of UAVs ``idx`` ([k]) flying ``perm`` under ``sched``, ``lat``
    [k, T, 3] their lattice positions."""
    j = perm[idx]
    return _deviation(problem.arclen[idx, j], problem.traj[idx, j], sched.wait[idx],
                      sched.flight_time[idx], times, lat)


def _with_deviation(problem: AssignProblem, lat, dev):
    """``lat`` [k, T, 3] with :func:`_deviation`'s ``dev`` [k, T] as a 4th channel when the
    problem bounds separation between instants (``sep_bound``), else ``lat``."""
    return jnp.concatenate([lat, dev[..., None]], axis=-1) if problem.sep_bound else lat


def _positions(problem: AssignProblem, perm, sched: Schedule, times, idx):
    """``[T, C, k]`` positions of UAVs ``idx`` ([k]) at the lattice instants ``times`` ([T]);
    ``C = 4`` with ``sep_bound`` (channel 3: :func:`_deviation`), else 3."""
    t = jnp.broadcast_to(times, (idx.shape[0], times.shape[0]))
    lat = _uav_points(problem, perm, sched, idx, t)
    if problem.sep_bound:
        lat = _with_deviation(problem, lat, _uav_deviation(problem, perm, sched, idx, times, lat))
    return jnp.transpose(lat, (1, 2, 0))


def _cpa(times, pos, ia, ib, r_lo, r_hi, lo, hi, with_time: bool):
    """Closest approach of the UAV pairs ``(ia, ib)`` (int arrays of one shape ``P``) while
    both are airborne.

    ``pos`` [T, 3, N]: every UAV's position at the lattice ``times`` [T]; ``lo``, ``hi`` [P]:
    the interval both are airborne; ``r_lo``, ``r_hi`` [3, P]: their exact relative position
    (a - b) at ``lo`` and ``hi``. The relative position is taken at the lattice instants inside
    ``[lo, hi]`` and at its two ends, linear in between (an instant before ``lo`` counts as
    ``lo``, after ``hi`` as ``hi``), and the closest point of approach of each piece is found
    exactly. One ``lax.scan`` over the instants on ``[P]`` arrays (on CPU several times
    faster than ``[P, T]`` intermediates: a running minimum).

    ``pos`` [T, 4, N] (``sep_bound``): channel 3 is each UAV's :func:`_deviation` over the
    interval ending at that instant, and a piece's closest approach is the chord's less both
    UAVs' deviations (twice theirs on a piece cut by ``lo`` or ``hi``: the chord from an
    interval's end off the lattice strays from the lattice chord by at most the deviation;
    none on a piece wholly outside ``[lo, hi]``, a point), at least 0: a lower bound of the
    closest approach of the motions themselves.

    Returns ``(squared distance [P], time [P] or None)``; the first minimum wins.
    """
    bounded = pos.shape[1] == 4

    def rel(t, x):
        r = x[:3, ia] - x[:3, ib]  # [3, *P]
        return where(t < lo, r_lo, where(t > hi, r_hi, r))

    def step(carry, x):
        best, when, r0, t0 = carry
        t1, x1 = x
        r1 = rel(t1, x1)
        dr = r1 - r0
        dd = jnp.sum(dr * dr, axis=0)
        s = clip(-jnp.sum(r0 * dr, axis=0) / where(dd > 0, dd, 1), 0, 1)
        gap = r0 + s * dr
        sq = jnp.sum(gap * gap, axis=0)
        if bounded:
            cut = where((t1 <= lo) | (t0 >= hi), 0.0, where((t0 < lo) | (t1 > hi), 2.0, 1.0))
            sq = jnp.maximum(jnp.sqrt(sq) - cut * (x1[3, ia] + x1[3, ib]), 0) ** 2
        better = sq < best
        best = where(better, sq, best)
        if with_time:
            a0, a1 = clip(t0, lo, hi), clip(t1, lo, hi)
            when = where(better, a0 + s * (a1 - a0), when)
        return (best, when, r1, t1), None

    r0 = rel(times[0], pos[0])
    init = (jnp.full(lo.shape, jnp.inf, r0.dtype), jnp.zeros(lo.shape, r0.dtype) if with_time
            else None, r0, times[0])
    (best, when, _, _), _ = jax.lax.scan(step, init, (times[1:], pos[1:]))
    return best, when


def _ends(problem: AssignProblem, perm, sched: Schedule, ia, ib):
    """For UAV sets ``ia`` [A] and ``ib`` [B]: ``lo``, ``hi`` [A, B] (the interval both are
    airborne) and ``r_lo``, ``r_hi`` [3, A, B] (relative positions a - b there, exact). One
    batched lookup per UAV on its own route (no per-pair copies of the routes)."""
    w, arr = sched.wait, sched.arrival
    lo = jnp.maximum(w[ia][:, None], w[ib][None, :])
    hi = jnp.minimum(arr[ia][:, None], arr[ib][None, :])
    na, nb = ia.shape[0], ib.shape[0]
    pa = _uav_points(problem, perm, sched, ia, jnp.concatenate([lo, hi], axis=1))  # [A, 2B, 3]
    pb = _uav_points(problem, perm, sched, ib, jnp.concatenate([lo.T, hi.T], axis=1))  # [B, 2A, 3]
    r_lo = jnp.moveaxis(pa[:, :nb] - jnp.swapaxes(pb[:, :na], 0, 1), -1, 0)
    r_hi = jnp.moveaxis(pa[:, nb:] - jnp.swapaxes(pb[:, na:], 0, 1), -1, 0)
    return lo, hi, r_lo, r_hi


def _on_route(problem: AssignProblem, perm) -> Array:
    """``[N]`` bool: UAV ``i`` flies one of its ``routes`` under ``perm`` (not a placeholder)."""
    return jnp.any(problem.routes == perm[:, None], axis=1)


def _route_slots(problem: AssignProblem) -> Array:
    """``[N, M]`` int32: the column of mission point ``j`` in UAV ``i``'s ``routes``, -1 where
    it has none (the identity when ``routes`` is None)."""
    n, m = problem.length.shape
    if problem.routes is None:
        return jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32), (n, m))
    k = problem.routes.shape[1]
    return jnp.full((n, m), -1, jnp.int32).at[jnp.arange(n)[:, None], problem.routes].set(
        jnp.broadcast_to(jnp.arange(k, dtype=jnp.int32), (n, k)))


def _cpa_inputs(problem: AssignProblem, perm, sched: Schedule):
    """:func:`_cpa`'s inputs for every UAV pair ``i < j`` (``np.triu_indices`` order):
    ``(times [T], pos [T, 3, N], r_lo, r_hi [3, P], lo, hi [P])``; ``N >= 2``."""
    n = problem.n
    times = _lattice(problem, sched)
    w, arr = sched.wait, sched.arrival
    lo = jnp.maximum(w[:, None], w[None, :])
    hi = jnp.minimum(arr[:, None], arr[None, :])
    # Every UAV at the lattice instants and at its interval ends with every other UAV: one
    # batched lookup on its own route ([N, T + 2N] instants).
    nt = times.shape[0]
    q = jnp.concatenate([jnp.broadcast_to(times, (n, nt)), lo, hi], axis=1)
    pts = _uav_points(problem, perm, sched, jnp.arange(n), q)  # [N, T + 2N, 3]
    lat = pts[:, :nt]
    if problem.sep_bound:
        dev = _uav_deviation(problem, perm, sched, jnp.arange(n), times, lat)
        lat = _with_deviation(problem, lat, dev)
    pos = jnp.transpose(lat, (1, 2, 0))  # [T, 3, N] ([T, 4, N] with sep_bound)
    e_lo, e_hi = pts[:, nt:nt + n], pts[:, nt + n:]  # [N, N, 3]: i at lo_ij, hi_ij
    r_lo = jnp.moveaxis(e_lo - jnp.swapaxes(e_lo, 0, 1), -1, 0)
    r_hi = jnp.moveaxis(e_hi - jnp.swapaxes(e_hi, 0, 1), -1, 0)
    iu, ju = (jnp.asarray(x) for x in np.triu_indices(n, 1))
    return times, pos, r_lo[:, iu, ju], r_hi[:, iu, ju], lo[iu, ju], hi[iu, ju]


def _separation(problem: AssignProblem, perm, sched: Schedule, with_time: bool = True):
    """C8 over every UAV pair: ``(violated, distance, time)``, each ``[N, N]`` (time zeros
    unless ``with_time``).

    A pair (i, j) is airborne together over ``[lo, hi] = [max(w_i, w_j), min(arrival_i,
    arrival_j)]`` (:func:`_cpa` on the problem's lattice plus those two ends), so its result
    depends on the two UAVs alone; each pair is computed once (i < j) and mirrored, so the
    matrices are symmetric bit for bit. A pair never airborne together, a pair with a UAV on
    a placeholder (a mission point outside its ``routes``), and the diagonal give ``+inf``.
    """
    n = problem.n
    dtype = problem.length.dtype
    if n < 2:
        return jnp.zeros((n, n), bool), jnp.full((n, n), jnp.inf, dtype), jnp.zeros((n, n), dtype)
    iu, ju = (jnp.asarray(x) for x in np.triu_indices(n, 1))
    times, pos, r_lo, r_hi, lo, hi = _cpa_inputs(problem, perm, sched)
    sq, when = _cpa(times, pos, iu, ju, r_lo, r_hi, lo, hi, with_time)
    d = where(lo > hi, jnp.inf, jnp.sqrt(sq))
    if problem.routes is not None:  # a UAV on a placeholder (no route) takes no part
        on = _on_route(problem, perm)
        d = where(on[iu] & on[ju], d, jnp.inf)
    dist = jnp.full((n, n), jnp.inf, dtype).at[iu, ju].set(d).at[ju, iu].set(d)
    time = jnp.zeros((n, n), dtype)
    if with_time:
        time = time.at[iu, ju].set(when).at[ju, iu].set(when)
    return dist < problem.min_sep, dist, time


def _batch_totals(problem: AssignProblem, perms) -> Array:
    """Eq. (11) totals of the permutations ``perms`` ([B, N]): each one's
    ``_evaluate(problem, perm, with_time=False).total``, bit for bit, with one closest-approach
    scan (:func:`_cpa`) for the whole batch, the batch on the arrays' inner axis: a vmapped scan
    keeps its batch outermost, where each step's ``[3, P]`` pieces are too small to vectorise
    well (on CPU this scan runs ~1.4x faster on Experiment 2's batches of 60)."""
    if problem.n < 2:
        return jax.vmap(lambda q: _evaluate(problem, q, with_time=False).total)(perms)
    return _batch_scores(problem, None, perms)[0]


def _batch_scores(problem: AssignProblem, table, perms, strict: bool = True):
    """``(totals [B], violation counts [B], found)`` of the permutations ``perms`` ([B, N],
    N >= 2): `_evaluate`'s ``total`` and ``n_violations`` of each, separation counted as the
    searches count it. With a :class:`_TimedTable`, looked up (:func:`_timed_lookup`; where a
    motion is not listed, ``strict`` computes the batch's separation in full, else ``found``
    says whether all were); otherwise one closest-approach scan for the batch
    (:func:`_batch_n_sep`). The one body of :func:`_batch_totals`, :func:`_timed_totals` and
    :func:`_method_scores`."""
    p = problem
    found = jnp.array(True)
    if isinstance(table, _TimedTable):
        n_sep, ok, sched, base = _timed_lookup(p, table, perms)
        if strict:
            n_sep = jax.lax.cond(jnp.all(ok), lambda: n_sep,
                                 lambda: _batch_n_sep(p, perms, sched))
        else:
            found = jnp.all(ok)
    else:
        def prep(q):
            sc = schedule(p, q)
            return sc, _base(p, q, sc)

        sched, base = jax.vmap(prep)(perms)
        n_sep = _batch_n_sep(p, perms, sched)
    return _batch_total(p, base, sched, n_sep), base.count + n_sep, found


def _batch_total(p: AssignProblem, base: _Base, sched: Schedule, n_sep) -> Array:
    """:func:`_total` of a batch (``base``, ``sched`` batched) with ``n_sep`` [B] separation
    violations."""
    return jax.vmap(lambda b, sc, k: _total(p, b, sc, b.count + k))(base, sched, n_sep)


def _batch_n_sep(p: AssignProblem, perms, sched: Schedule) -> Array:
    """``[B]`` separation violations (C8) of the permutations ``perms`` ([B, N], ``N >= 2``)
    under their schedules ``sched`` (batched): :func:`_separation`'s count, with one
    closest-approach scan for the whole batch (see :func:`_batch_totals`)."""
    iu, ju = (jnp.asarray(x) for x in np.triu_indices(p.n, 1))
    times, pos, r_lo, r_hi, lo, hi = jax.vmap(lambda q, s: _cpa_inputs(p, q, s))(perms, sched)
    last = lambda x: jnp.moveaxis(x, 0, -1)  # noqa: E731 (the batch axis last)
    sq, _ = _cpa(times.T, last(pos), iu, ju, last(r_lo), last(r_hi), lo.T, hi.T, False)
    d = where(lo.T > hi.T, jnp.inf, jnp.sqrt(sq))  # [P, B]
    if p.routes is not None:
        on = jax.vmap(lambda q: _on_route(p, q))(perms).T  # [N, B]
        d = where(on[iu] & on[ju], d, jnp.inf)
    return jnp.sum(d < p.min_sep, axis=0, dtype=jnp.int32)


def _rows(problem: AssignProblem, perm, sched: Schedule, times, pos, idx):
    """Separation distances of UAVs ``idx`` ([k]) with every UAV, ``[k, N]`` (``pos``: every
    UAV's lattice positions under ``perm``, [T, 3, N]); the same numbers as
    :func:`_separation`'s rows."""
    n = problem.n
    lo, hi, r_lo, r_hi = _ends(problem, perm, sched, idx, jnp.arange(n))
    ia = jnp.broadcast_to(idx[:, None], lo.shape)
    ib = jnp.broadcast_to(jnp.arange(n)[None, :], lo.shape)
    sq, _ = _cpa(times, pos, ia, ib, r_lo, r_hi, lo, hi, False)
    return _row_distances(problem, perm, sq, lo, hi, idx)


def _row_distances(problem: AssignProblem, perm, sq, lo, hi, uav):
    """Separation rows ``[k, N]`` of UAVs ``uav`` ([k]) with every UAV from the closest
    approaches' squares ``sq`` on the airborne intervals ``[lo, hi]`` ([k, N]): +inf with
    itself, where the two are never both airborne, and (with ``routes``) where either flies
    a placeholder, as in :func:`_separation`."""
    ib = jnp.arange(problem.n)[None, :]
    d = where((lo > hi) | (ib == uav[:, None]), jnp.inf, jnp.sqrt(sq))
    if problem.routes is not None:  # as in _separation: placeholders take no part
        on = _on_route(problem, perm)
        d = where(on[uav][:, None] & on[ib], d, jnp.inf)
    return d


def _given_timing(problem: AssignProblem, perm, speed, wait) -> Schedule:
    d = problem.length[jnp.arange(problem.n), perm]
    ft = where(d > 0, d / where(d > 0, speed, 1), 0)
    return Schedule(speed=speed, wait=wait, flight_time=ft, arrival=wait + ft)


class _Base(eqx.Module):
    """Everything of an evaluation but separation (per-UAV and order constraints)."""

    d: Array
    value: Array
    lower: Array
    upper: Array
    uav_violated: Array
    before: Array
    after: Array
    count: Array  # violations without separation


def _base(p: AssignProblem, perm, sched: Schedule) -> _Base:
    n = p.n
    rows = jnp.arange(n)
    d = p.length[rows, perm]
    zeros = jnp.zeros_like(d)
    value = jnp.stack(
        [d, sched.speed, sched.flight_time, p.need[perm], sched.wait,
         (~p.path_ok[rows, perm]).astype(d.dtype)]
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
    count = jnp.sum(uav_violated, dtype=jnp.int32) + jnp.sum(before >= after, dtype=jnp.int32)
    if p.routes is not None:
        # A UAV on a placeholder (a pair never searched) flies no route, so its separation
        # cannot be judged: it counts as conflicting with each of the other N - 1 UAVs, on top
        # of its path violation. Else, in a dense swarm, moving a UAV with separation
        # conflicts onto a pair never searched lowers the count (the stress harness's
        # var-big30m-swarm64, seed 0: 17 of 64 UAVs on placeholders in the final plan).
        count = count + (n - 1) * jnp.sum(~_on_route(p, perm), dtype=jnp.int32)
    return _Base(d, value, lower, upper, uav_violated, before, after, count)


def _total(p: AssignProblem, base: _Base, sched: Schedule, count):
    # One expression for every caller, so a bound and a total agree bit for bit.
    return (p.mu * jnp.sum(base.d) + p.lam * jnp.max(sched.flight_time)
            + p.tau * (p.violation * count))


def _bound(p: AssignProblem, perm) -> Array:
    """Eq. (11) without the separation violations: a lower bound of the total of ``perm``
    (equal to it when no UAV pair conflicts)."""
    sched = schedule(p, perm)
    base = _base(p, perm, sched)
    return _total(p, base, sched, base.count)


def _evaluate(
    problem: AssignProblem, perm: Int[Array, " N"], speed=None, wait=None, with_time: bool = True
) -> AssignResult:
    p = problem
    perm = jnp.asarray(perm, jnp.int32)
    if speed is None:
        sched = schedule(p, perm)
    else:
        sched = _given_timing(p, perm, _float(speed), _float(wait))
    base = _base(p, perm, sched)
    pair_violated, pair_distance, pair_time = _separation(p, perm, sched, with_time)
    viol = Violations(
        uav_violated=base.uav_violated,
        uav_value=base.value,
        uav_lower=base.lower,
        uav_upper=base.upper,
        order_violated=base.before >= base.after,  # Eq. (22): strict order
        order_before=base.before,
        order_after=base.after,
        pair_violated=pair_violated,
        pair_distance=pair_distance,
        pair_time=pair_time,
    )
    count = base.count + jnp.sum(jnp.triu(pair_violated, 1), dtype=jnp.int32)
    return AssignResult(
        perm=perm,
        speed=sched.speed,
        wait=sched.wait,
        flight_time=sched.flight_time,
        arrival=sched.arrival,
        total=_total(p, base, sched, count),
        distance=jnp.sum(base.d),
        time=jnp.max(sched.flight_time),
        penalty=p.violation * count,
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


# --------------------------------------------------------------------------- separation table

#: Windows of lattice instants in :func:`_sep_table`'s pruning bound.
_TABLE_WINDOWS = 127
#: Largest ``C(N, 2) N^2`` (UAV pairs x mission-point pairs) the table holds (one byte each).
_TABLE_MAX = 1 << 27


class _SepTable(eqx.Module):
    """C8 of every UAV pair on every pair of routes when neither UAV is delayed, precomputed.

    With the timing rule a UAV leaves at ``wmin`` and flies at ``vmax`` unless an order
    constraint delays it, so its motion is fixed by its route alone; then a UAV pair's
    separation on the lattice depends on the two routes only, and the permutation DE's Eq. (11)
    needs just a lookup (:func:`_table_totals`). The routes of UAV ``i`` are its row of the
    problem's ``routes`` (``K`` of them; every mission point when ``routes`` is None, ``K = M``):
    a placeholder takes no part in separation, so it costs the table nothing.
    ``viol[p, a, b]``: UAVs ``iu[p] < ju[p]`` flying their ``a``-th and ``b``-th routes on the
    lattice ``linspace(lo, hi)`` come closer than ``min_sep`` (the same numbers as
    :func:`_separation`). ``slot``: ``[N, M]`` the route column of each pair (-1: none, see
    :func:`_route_slots`). ``pos``: ``[N, K, T, 3]`` every undelayed UAV on each of its routes at
    the lattice instants; ``ft``: ``[N, M]`` its flight time on every pair.
    """

    viol: Array
    slot: Array
    pos: Array
    ft: Array
    lo: Array
    hi: Array
    n_exact: Array  # quads whose closest approach was computed (the rest were pruned)


def _n_routes(problem: AssignProblem) -> int:
    """``K``: the routes per UAV (the columns of ``routes``; ``M`` when every pair has one)."""
    return problem.length.shape[1] if problem.routes is None else problem.routes.shape[1]


def _use_table(problem: AssignProblem) -> bool:
    """Whether the DE scores separation by :class:`_SepTable`: the rows it still computes per
    individual (UAVs an order constraint may delay) are fewer than the UAV pairs."""
    n, o, k = problem.n, problem.order.shape[0], _n_routes(problem)
    return n >= 2 and min(n, o) * n < n * (n - 1) // 2 and n * (n - 1) // 2 * k * k <= _TABLE_MAX


def _undelayed(problem: AssignProblem) -> Schedule:
    """The timing rule's schedule of UAV ``i`` flying to ``j`` when nothing delays it, ``[N, M]``
    fields (:func:`schedule` itself, on the problem without order constraints)."""
    p = eqx.tree_at(lambda q: q.order, problem, jnp.zeros((0, 2), jnp.int32))
    s = jax.vmap(lambda j: schedule(p, jnp.full(p.n, j, jnp.int32)))(jnp.arange(p.n))
    return jax.tree_util.tree_map(lambda x: x.T, s)


def _sep_table(problem: AssignProblem, chunk: int = 4096) -> _SepTable:
    """:class:`_SepTable` of ``problem``: :func:`_motion_table` of every UAV's undelayed motion
    on each of its ``routes`` (``N (N - 1) / 2 x K^2`` quads: with candidate pairs, the
    placeholders of the pairs not searched are neither bounded nor scanned)."""
    p = problem
    n = p.n
    und = _undelayed(p)
    rows = jnp.arange(n)[:, None]
    if p.routes is None:  # every pair: the routes are the mission points themselves
        routes = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (n, n))
    else:
        routes = p.routes
    k = routes.shape[1]
    ft, arr = und.flight_time[rows, routes], und.arrival[rows, routes]  # [N, K]
    viol, pos, lo0, hi0, count = _motion_table(p, routes, jnp.broadcast_to(p.wmin[:, None],
                                                                           (n, k)), ft, arr, chunk)
    return _SepTable(viol=viol, slot=_route_slots(p), pos=pos, ft=und.flight_time, lo=lo0,
                     hi=hi0, n_exact=count)


def _motion_table(problem: AssignProblem, route, wait, ft, arr, chunk: int = 4096):
    """C8 of every UAV pair for every pair of their listed motions, on the problem's lattice
    ``linspace(*_lattice_span)``: ``(viol [P, R, R], pos [N, R, T, 3], lo, hi, n_exact)``.

    UAV ``i``'s motion ``r`` flies its path to mission point ``route[i, r]``, leaving at
    ``wait[i, r]`` for a flight of ``ft[i, r]`` (arriving at ``arr[i, r] = wait + ft``), all
    ``[N, R]``. ``viol[p, a, b]``: UAVs ``iu[p] < ju[p]`` (``np.triu_indices`` order) in their
    motions ``a`` and ``b`` come closer than ``min_sep`` (the same numbers as
    :func:`_separation` for that timing); ``pos``: each motion at the lattice instants.

    Each quad (UAV pair, motion pair) is first bounded: over ``_TABLE_WINDOWS`` windows of the
    lattice, a UAV stays within ``speed x half the window`` of its position at the window's
    middle instant, so when in every window both are airborne together the two balls are
    farther apart than ``min_sep`` (with a margin for rounding), the pair cannot conflict.
    Only the other quads get :func:`_cpa` (in chunks of ``chunk``, a ``while_loop`` over as
    many as there are), with the same formulas and inputs as :func:`_separation`. Quads of
    two motions to one mission point (no permutation flies them) are skipped.
    """
    p = problem
    n = p.n
    nt = p.n_time
    rows = jnp.arange(n)[:, None]
    arc, traj = p.arclen[rows, route], p.traj[rows, route]  # [N, R, S(, 3)]
    k = route.shape[1]
    lo0, hi0 = _lattice_span(p)
    times = jnp.linspace(lo0, hi0, nt)
    pos = jax.vmap(lambda i: _points_on(arc[i], traj[i], wait[i], ft[i],
                                        jnp.broadcast_to(times, (k, nt))))(jnp.arange(n))
    if p.sep_bound:  # [N, R, T, 4]: the deviation from the lattice chords as channel 3
        pos = _with_deviation(p, pos, jax.vmap(
            lambda i: _deviation(arc[i], traj[i], wait[i], ft[i], times, pos[i]))(jnp.arange(n)))
    # The bound: windows of consecutive instants [k0, k1] (shared ends). Flying at most
    # `speed` along its route, a UAV is within speed x (t - t_k0) of its position at t_k0 and
    # speed x (t_k1 - t) of that at t_k1, so within speed x (t_k1 - t_k0) / 2 of their midpoint.
    nw = min(_TABLE_WINDOWS, nt - 1)
    k0 = (np.arange(nw) * (nt - 1)) // nw
    k1 = (np.arange(1, nw + 1) * (nt - 1)) // nw
    t0, t1 = times[k0], times[k1]
    speed = where(ft > 0, arc[..., -1] / where(ft > 0, ft, 1), 0)  # [N, R]
    radius = jnp.swapaxes(speed[..., None] * ((t1 - t0) * 0.5005), 1, 2)  # [N, W, R]
    if p.sep_bound:  # the bound is at most 4 deviations below the motions' own distance
        radius = radius + 4.004 * jnp.max(pos[..., 3], axis=-1)[:, None, :]
    centre = jnp.transpose((pos[:, :, k0, :3] + pos[:, :, k1, :3]) * 0.5, (0, 3, 2, 1))  # [N, 3, W, R]
    scale = jnp.max(jnp.abs(p.traj)) + jnp.max(p.arclen)
    reach = p.min_sep * 1.001 + 1e-5 * scale  # farther than this: no conflict, rounding included
    iu, ju = (jnp.asarray(x) for x in np.triu_indices(n, 1))
    npairs = iu.shape[0]

    def candidates(q):
        i, j = iu[q], ju[q]
        lo = jnp.maximum(wait[i][:, None], wait[j][None, :])  # [R, R]
        hi = jnp.minimum(arr[i][:, None], arr[j][None, :])
        ci, cj = centre[i], centre[j]
        sq = sum((ci[c][:, :, None] - cj[c][:, None, :]) ** 2 for c in range(3))  # [W, R, R]
        lim = reach + radius[i][:, :, None] + radius[j][:, None, :]
        live = (t1[:, None, None] >= lo) & (t0[:, None, None] <= hi)  # windows meeting [lo, hi]
        near = jnp.any(live & (sq <= lim * lim), axis=0)
        same = route[i][:, None] == route[j][None, :]  # one mission point: no permutation
        return (lo <= hi) & near & ~same

    cand = _batched_map(candidates, jnp.arange(npairs),
                        max(1, min(npairs, 2 ** 14 // (k * k))))
    flat = cand.reshape(-1)
    size = flat.shape[0]
    count = jnp.sum(flat, dtype=jnp.int32)
    n_chunks = -(-size // chunk)
    (ids,) = jnp.nonzero(flat, size=n_chunks * chunk, fill_value=size)
    k2 = k * k

    flat_pos = jnp.transpose(pos.reshape(n * k, nt, pos.shape[-1]), (1, 2, 0))  # [T, C, N R]

    def quads(ids):
        valid = ids < size
        q = where(valid, ids, 0)
        pr, ab = q // k2, q % k2
        a, b = ab // k, ab % k
        i, j = iu[pr], ju[pr]
        lo = jnp.maximum(wait[i, a], wait[j, b])
        hi = jnp.minimum(arr[i, a], arr[j, b])
        arcs = jnp.concatenate([arc[i, a], arc[j, b]])
        pts = jnp.concatenate([traj[i, a], traj[j, b]])
        ends = _points_on(arcs, pts, jnp.concatenate([wait[i, a], wait[j, b]]),
                          jnp.concatenate([ft[i, a], ft[j, b]]),
                          jnp.tile(jnp.stack([lo, hi], axis=1), (2, 1)))  # [2C, 2, 3]
        c = ids.shape[0]
        r_lo = (ends[:c, 0] - ends[c:, 0]).T
        r_hi = (ends[:c, 1] - ends[c:, 1]).T
        sq, _ = _cpa(times, flat_pos, i * k + a, j * k + b, r_lo, r_hi, lo, hi, False)
        d = where(lo > hi, jnp.inf, jnp.sqrt(sq))
        return where(valid, ids, size), d < p.min_sep

    def body(c):
        step, viol = c
        at, v = quads(jax.lax.dynamic_slice(ids, (step * chunk,), (chunk,)))
        return step + 1, viol.at[at].set(v, mode="drop")

    _, viol = jax.lax.while_loop(lambda c: c[0] * chunk < count, body,
                                 (jnp.array(0), jnp.zeros(size, bool)))
    return viol.reshape(npairs, k, k), pos, lo0, hi0, count


#: Largest ``C(N, 2) R^2`` (UAV pairs x motion pairs) a :class:`_TimedTable` holds.
_TIMED_MAX = 1 << 18


class _TimedTable(eqx.Module):
    """C8 of every UAV pair for every pair of the motions the timing rule can give them, where
    order constraints delay UAVs (Experiment 2), precomputed (:func:`_motion_table`).

    A UAV's motion is its route, wait and flight time. With the timing rule, UAV ``i`` flying
    to ``j`` arrives at its earliest ``E(i, j)``, or, delayed by an order pair ``o = (a, b)``
    with ``j = b`` whose mission point ``a`` UAV ``u`` strikes undelayed, at
    ``E(u, a) + order_margin``. So its motions are listed as ``R = M + O N`` rows:
    ``r = j`` undelayed to ``j``; ``r = M + o N + u`` delayed by ``(o, u)``, to ``b_o``
    (:func:`_timing`'s speed, wait and flight time for that arrival). An individual's UAV is
    looked up by value (:func:`_timed_totals`): the row with its route and the same wait and
    flight time, bit for bit; an individual with a UAV in none of them (an order chain delays
    an ``a``, or the ulp of another program's rounding) is scored in full, so every total is
    ``_evaluate``'s. ``viol``: ``[P, R, R]``; ``route``, ``wait``, ``ft``: ``[N, R]``.
    """

    viol: Array
    route: Array
    wait: Array
    ft: Array
    lo: Array
    hi: Array
    n_exact: Array  # quads whose closest approach was computed (the rest were pruned)


def _n_motions(problem: AssignProblem) -> int:
    """``R`` of :class:`_TimedTable`: ``M + O N``."""
    return problem.length.shape[1] + problem.order.shape[0] * problem.n


def _use_timed(problem: AssignProblem) -> bool:
    """Whether the DE scores separation by :class:`_TimedTable`: order constraints, every pair
    searched, no :class:`_SepTable`, and at most ``_TIMED_MAX`` quads."""
    n, o = problem.n, problem.order.shape[0]
    return (n >= 2 and o > 0 and problem.routes is None and not _use_table(problem)
            and n * (n - 1) // 2 * _n_motions(problem) ** 2 <= _TIMED_MAX)


def _timed_table(problem: AssignProblem, chunk: int = 4096) -> _TimedTable:
    """:class:`_TimedTable` of ``problem`` (``routes`` None).

    The timing is :func:`schedule`'s expressions on arrays whose last axis is the UAV, as in
    :func:`schedule` (``[..., N]``): XLA's CPU code can round ``wmin + d / vmax`` an ulp apart
    where ``vmax`` is constant along the inner loop, and a motion found an ulp apart is not
    found (the batch is scored in full)."""
    p = problem
    n, m, o = p.n, p.length.shape[1], p.order.shape[0]
    d = p.length.T  # [M, N]: d[j, i] = d(i, j)
    t_fast = d / p.vmax
    t_cap = jnp.maximum(t_fast, jnp.minimum(d / p.vmin, p.max_time))
    earliest = p.wmin + t_fast
    latest = p.wmax + t_cap
    a, b = p.order[:, 0], p.order[:, 1]
    # Delayed by (o, u): UAV i flies to b_o, pushed to E(u, a_o) + margin when that is <= L.
    want = (earliest[a] + p.order_margin)[:, :, None]  # [O, N (u), 1]
    e_b, l_b = earliest[b][:, None], latest[b][:, None]  # [O, 1, N (i)]
    arr_d = jnp.maximum(e_b, where(want <= l_b, want, -jnp.inf))  # [O, N (u), N (i)]
    full = lambda x: jnp.broadcast_to(x[b][:, None], (o, n, n)).reshape(o * n, n)  # noqa: E731
    _, wait, ft = _timing(jnp.concatenate([d, full(d)]), jnp.concatenate([t_fast, full(t_fast)]),
                          jnp.concatenate([earliest, full(earliest)]),
                          jnp.concatenate([earliest, arr_d.reshape(o * n, n)]),
                          p.vmin, p.vmax, p.wmin, p.wmax)  # [R, N]
    wait, ft = wait.T, ft.T  # [N, R]
    route = jnp.concatenate([jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32), (n, m)),
                             jnp.broadcast_to(b[None, :, None], (n, o, n)).reshape(n, o * n)],
                            axis=1)  # [N, R]: row M + o N + u flies to b_o
    viol, _, lo0, hi0, count = _motion_table(p, route, wait, ft, wait + ft, chunk)
    return _TimedTable(viol=viol, route=route, wait=wait, ft=ft, lo=lo0, hi=hi0, n_exact=count)


def _maybe_table(problem: AssignProblem) -> _SepTable | _TimedTable | None:
    """:func:`_sep_table` where :func:`_use_table` says it pays, :func:`_timed_table` where
    :func:`_use_timed` does, else ``None``."""
    if _use_table(problem):
        return _sep_table(problem)
    return _timed_table(problem) if _use_timed(problem) else None


def _table_totals(problem: AssignProblem, table: _SepTable | _TimedTable, perms,
                  strict: bool = True):
    """Eq. (11) totals of the permutations ``perms`` ([B, N]) with separation from ``table``,
    the same numbers as ``_evaluate(problem, perm, with_time=False).total``.

    UAVs whose timing differs from the undelayed one (at most ``min(N, O)``: those an order
    constraint delays) get their separation rows computed in full (:func:`_rows`); the other
    UAV pairs are looked up (a UAV on a placeholder: no conflict, as in :func:`_separation`).
    When some individual's lattice differs from the table's (a schedule beyond
    :func:`_lattice_span`), or more UAVs are delayed, the whole batch is scored in full instead.
    A :class:`_TimedTable` is read by :func:`_timed_totals`.

    ``strict=False``: no fallback is traced; returns ``(totals, found)``, ``found`` a bool
    scalar: every individual was looked up (then ``totals`` are the strict ones, bit for bit
    the same program up to the fallback); else ``totals`` are meaningless and the caller must
    run again strictly (see `fdsjax._plan._assign_stage`).
    """
    if isinstance(table, _TimedTable):
        return _timed_totals(problem, table, perms, strict)
    total, _, found = _table_scores(problem, table, perms, strict)
    return total if strict else (total, found)


def _table_scores(problem: AssignProblem, table: _SepTable | _TimedTable, perms,
                  strict: bool = True):
    """``(totals [B], violation counts [B], found)`` of the permutations ``perms`` ([B, N])
    with separation from ``table``: :func:`_table_totals`' totals, and each one's
    ``n_violations`` as `_evaluate` counts it (``found`` as there; True with ``strict``)."""
    p = problem
    if isinstance(table, _TimedTable):
        return _batch_scores(p, table, perms, strict)
    n = p.n
    kmax = min(n, p.order.shape[0])
    iu, ju = (jnp.asarray(x) for x in np.triu_indices(n, 1))
    rows_n = jnp.arange(n)

    def one(q):
        s = schedule(p, q)
        base = _base(p, q, s)
        lo, hi = _lattice_ends(p, s)
        ok = (lo == table.lo) & (hi == table.hi)
        col = table.slot[rows_n, q]  # [N] each UAV's route column, -1: a placeholder
        at = jnp.maximum(col, 0)
        hit = table.viol[jnp.arange(iu.shape[0]), at[iu], at[ju]]
        if p.routes is not None:
            hit &= (col[iu] >= 0) & (col[ju] >= 0)
        # UAVs not flying as the table has them (delayed; or an ulp apart, which two programs'
        # roundings of the timing rule can give): their rows are computed, or all of them.
        changed = (s.wait != p.wmin) | (s.flight_time != table.ft[rows_n, q])
        ok &= jnp.sum(changed) <= kmax
        if kmax:
            idx = jnp.argsort(~changed, stable=True)[:kmax]
            times = jnp.linspace(lo, hi, p.n_time)
            pos = jnp.transpose(table.pos[rows_n, at], (1, 2, 0))  # [T, 3, N]
            pos = pos.at[:, :, idx].set(_positions(p, q, s, times, idx))
            d = _rows(p, q, s, times, pos, idx)  # [k, N]
            mine = jnp.zeros(n, bool).at[idx].set(True)
            hit &= ~(mine[iu] | mine[ju])
            extra = jnp.sum((d < p.min_sep) & (~mine[None, :] | (rows_n[None, :] > idx[:, None])),
                            dtype=jnp.int32)
        else:
            extra = jnp.array(0, jnp.int32)
        n_sep = jnp.sum(hit, dtype=jnp.int32) + extra
        return _total(p, base, s, base.count + n_sep), base.count + n_sep, ok, s, base

    fast, count, ok, sched, base = jax.vmap(one)(perms)
    if not strict:
        return fast, count, jnp.all(ok)
    return (*_or_in_full(p, perms, (fast, count), ok, sched, base), jnp.array(True))


def _or_in_full(p: AssignProblem, perms, fast, ok, sched, base):
    """``fast`` (totals and violation counts looked up) if every ``ok``, else the batch's
    in full (`_evaluate`'s: its schedule and base are ``sched`` and ``base``)."""
    def full():
        def total(q, s, b):
            viol, _, _ = _separation(p, q, s, with_time=False)
            count = b.count + jnp.sum(jnp.triu(viol, 1), dtype=jnp.int32)
            return _total(p, b, s, count), count

        return jax.vmap(total)(perms, sched, base)

    return jax.lax.cond(jnp.all(ok), lambda: fast, full)


def _timed_totals(problem: AssignProblem, table: _TimedTable, perms, strict: bool = True):
    """Eq. (11) totals of the permutations ``perms`` ([B, N]) with separation from a
    :class:`_TimedTable`, the same numbers as ``_evaluate(problem, perm, with_time=False).total``
    (:func:`_timed_lookup`). When some UAV's motion is not listed, or an individual's lattice
    differs from the table's, the whole batch's separation is computed in full instead
    (:func:`_batch_n_sep`, the DE's evaluation without a table). ``strict=False``:
    ``(totals, found)`` without the fallback, as :func:`_table_totals`."""
    total, _, found = _batch_scores(problem, table, perms, strict)
    return total if strict else (total, found)


def _timed_lookup(problem: AssignProblem, table: _TimedTable, perms):
    """``(n_sep [B], ok [B], schedules, bases)`` of the permutations ``perms`` ([B, N]): each
    UAV pair's C8 looked up at the two UAVs' motions, found by value (the row of its route
    with its wait and flight time, bit for bit); ``ok``: every UAV's motion was found and the
    lattice is the table's (else ``n_sep`` is meaningless)."""
    p = problem
    iu, ju = (jnp.asarray(x) for x in np.triu_indices(p.n, 1))
    pairs = jnp.arange(iu.shape[0])

    def one(q):
        s = schedule(p, q)
        base = _base(p, q, s)
        lo, hi = _lattice_ends(p, s)
        match = ((table.route == q[:, None]) & (table.wait == s.wait[:, None])
                 & (table.ft == s.flight_time[:, None]))  # [N, R]
        ok = (lo == table.lo) & (hi == table.hi) & jnp.all(jnp.any(match, axis=1))
        r = jnp.argmax(match, axis=1)
        return jnp.sum(table.viol[pairs, r[iu], r[ju]], dtype=jnp.int32), ok, s, base

    return jax.vmap(one)(perms)


def _method_scores(problem: AssignProblem, table, perms, strict: bool = True):
    """`MethodScore` of the permutations ``perms`` ([B, N], batched) and ``found``: each one's
    ``_evaluate(problem, perm)`` total and violation count, without its separation distances
    and times (what `fdsjax._plan._assign_stage` reports of its methods; the plan re-scores
    its chosen assignment in full). Separation counted as the searches count it: looked up in
    a :class:`_TimedTable` (:func:`_timed_lookup`; ``strict``: the batch's closest-approach
    scan where a motion is not listed, else ``found`` says whether all were), or without
    ``strict`` in a :class:`_SepTable` (:func:`_table_scores`), otherwise one
    closest-approach scan for the batch (:func:`_batch_n_sep`). Compiles in a fraction of a
    batched `_evaluate` (Experiment 2: ~0.4 against ~1.3 CPU-s with its table)."""
    if problem.n < 2:
        res = jax.vmap(lambda q: _evaluate(problem, q, with_time=False))(perms)
        return MethodScore(res.perm, res.total, res.n_violations), jnp.array(True)
    if isinstance(table, _SepTable) and not strict:
        # Looked up as the searches look up (the same numbers as the scan below, which the
        # strict stage keeps: this lookup's own fallback is a full evaluation per permutation).
        total, count, found = _table_scores(problem, table, perms, False)
        return MethodScore(jnp.asarray(perms, jnp.int32), total, count), found
    total, count, found = _batch_scores(problem, table, perms, strict)
    return MethodScore(jnp.asarray(perms, jnp.int32), total, count), found


# --------------------------------------------------------------------------- DE search


def code_bounds(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The DE box of the real codes of an ``n``-permutation: ``[-0.5, n - 0.5]`` per gene.

    :func:`~fdsjax._coding.correct_permutation` rounds to the nearest integer, so this box
    gives each of the ``n`` values a cell of the same width (``[0, n - 1]`` would give the two
    end values half-width cells); the corrected codes (integers) lie inside it.
    """
    return np.full(n, -0.5), np.full(n, n - 0.5)


def decode(codes: Float[Array, " N"], n: int) -> Int[Array, " N"]:
    """The permutation of a DE individual's codes (Rule 1 with the Figure 8 reading).

    After Rule 2 every stored gene is an integer, so a non-integer code is a gene the
    mutation has just changed: those genes keep their value, and a gene that held the same
    value gives it up (:func:`~fdsjax._coding.correct_permutation` with ``prefer``). A
    mutated gene that happens to land on an integer (a zero difference) counts as unchanged.
    """
    return correct_permutation(codes, n, prefer=codes != jnp.round(codes))


def _fitness(x, problem: AssignProblem):
    # Module-level so that Problem.fn keeps its identity between calls (no recompiling).
    return _evaluate(problem, decode(x, problem.n), with_time=False).total


def _codes(perm, dtype) -> Array:
    return codes_from_permutation(perm).astype(dtype)


def _write_back(state: State, n: int) -> State:
    """Rule 2: replace every individual's codes by the codes of its corrected permutation.
    The population and the best individual in one batch (one traced correction, not two:
    each row's codes are its own, the same values)."""
    fix = jax.vmap(lambda x: _codes(decode(x, n), x.dtype))
    both = fix(jnp.concatenate([state.population, state.best_x[None]]))
    return eqx.tree_at(lambda s: (s.population, s.best_x), state, (both[:-1], both[-1]))


def _redraw(key, state: State, problem: Problem, n: int, most: int) -> State:
    """Diversity: up to ``most`` individuals that repeat an earlier one's permutation are
    replaced by random permutations (evaluated; the best is kept)."""
    new = _random_perms(key, n, most, state.population.dtype)
    return _replace_duplicates(state, new, evaluate(problem, new))


def _random_perms(key, n: int, most: int, dtype) -> Array:
    """``most`` uniformly random permutations of ``0..n-1``: the ranks of random words (ties,
    of probability below ``n^2 / 2^33``, broken by position). One flat draw and a rank count
    instead of ``jr.permutation``'s split, draw and sort per permutation, which compiled for
    seconds inside the DE's scan."""
    return stable_ranks(random_words(key, (most, n))).astype(dtype)


def _replace_duplicates(state: State, new, new_f) -> State:
    """:func:`_redraw` given the evaluated random permutations ``new`` (``[most, N]``)."""
    pop, fit = state.population, state.fitness
    most = new.shape[0]
    same = jnp.all(pop[:, None, :] == pop[None, :, :], axis=-1)
    dup = jnp.any(jnp.triu(same, 1), axis=0)  # b repeats some a < b
    # The first `most` duplicates, then non-duplicates, in index order (a stable argsort of
    # ~dup, by a rank count: no sort in the program).
    rank = stable_ranks((~dup).astype(jnp.int32))
    idx = jnp.argmax(rank[None, :] == jnp.arange(most)[:, None], axis=1)
    take = dup[idx]
    pop = pop.at[idx].set(where(take[:, None], new, pop[idx]))
    fit = fit.at[idx].set(where(take, new_f, fit[idx]))
    i = jnp.argmin(fit)
    better = fit[i] < state.best_f
    return State(
        population=pop,
        fitness=fit,
        best_x=where(better, pop[i], state.best_x),
        best_f=where(better, fit[i], state.best_f),
        generation=state.generation,
    )


class _RuleTwo(AbstractSolver):
    """Wraps a solver: corrected codes written back after every generation (Rule 2),
    duplicated permutations redrawn (diversity), an optional seed individual.

    The fitness of an individual depends only on its corrected permutation, and correcting a
    corrected individual gives the same permutation, so the stored fitness stays exact.
    """

    inner: AbstractSolver
    n: int = eqx.field(static=True)
    redraw: int = eqx.field(static=True)
    seed: Array | None = None

    @property
    def population(self) -> int:
        return self.inner.population

    def evaluate(self, problem: Problem, x):
        # The batch's Eq. (11) in one scan (`_batch_totals`: `_fitness`'s numbers).
        if problem.fn is not _fitness:
            return super().evaluate(problem, x)
        perms = jax.vmap(lambda c: decode(c, self.n))(x)
        f = _batch_totals(problem.args, perms)
        f = f.astype(x.dtype)  # as `evaluate`: non-finite values count as +inf
        return where(jnp.isfinite(f), f, jnp.inf), self._wrap(perms, x.dtype, None)

    @property
    def _selects(self) -> bool:
        # The inner solver's `accept` is DE's greedy selection (`de_accept`: by fitness
        # alone, ADEA's and DE's): then the trials can be corrected (Rule 2) before it, by
        # the evaluation's own decoding, and the population it selects needs no write-back
        # (the same codes: a corrected individual decodes to itself). One decoding of the
        # batch per generation instead of two (`accept`).
        from ._de import ADEA, DE

        return type(self.inner).accept in (ADEA.accept, DE.accept)

    def _wrap(self, perms, dtype, e):
        # The evaluation's extra: ``(the batch's corrected codes, e)`` where `_selects`.
        return (_codes(perms, dtype), e) if self._selects else e

    def _unwrap(self, x, e):
        # (the batch to select from: its corrected codes where `_selects`, the inner extra)
        return (e[0], e[1]) if self._selects and isinstance(e, tuple) else (x, e)

    @property
    def fusable(self) -> bool:
        # `solve` runs the parts below (one evaluation per pass: the inner solver's trials
        # and the random permutations of the redraw, in one batch) when the inner solver
        # has them; `init`/`step` (the same results) serve direct callers and other solvers.
        return self.inner.fusable

    def init(self, key: PRNGKeyArray, problem: Problem) -> State:
        state = _write_back(self.inner.init(key, problem), self.n)
        if self.seed is None:
            return state
        x = _codes(self.seed, state.population.dtype)
        f = evaluate(problem, x[None])[0]
        pop = state.population.at[0].set(x)
        fit = state.fitness.at[0].set(f)
        i = jnp.argmin(fit)
        return State(pop, fit, pop[i], fit[i], state.generation)

    def step(self, key: PRNGKeyArray, state: State, problem: Problem) -> tuple[State, Info]:
        k_step, k_redraw = jr.split(key)
        state, info = self.inner.step(k_step, state, problem)
        state = _write_back(state, self.n)
        if self.redraw:
            state = _redraw(k_redraw, state, problem, self.n, self.redraw)
            info = eqx.tree_at(lambda i: i.best_f, info, state.best_f)
        return state, info

    # The parts `solve` fuses (see AbstractSolver): the batch is the inner solver's NP rows,
    # then `redraw` rows of random permutations (at generation 0, copies, evaluated and unused).
    # Correcting codes does not change their permutation, so writing them back before the
    # evaluation gives the same fitness as `init`'s writing back after it.

    def initial(self, key: PRNGKeyArray, problem: Problem):
        x = jax.vmap(lambda c: _codes(decode(c, self.n), c.dtype))(self.inner.initial(key, problem))
        if self.seed is not None:
            x = x.at[0].set(_codes(self.seed, x.dtype))
        return jnp.concatenate([x, x[: self.redraw]]) if self.redraw else x

    def _split(self, x, f, e):
        k = self.inner.population
        head = lambda t: jax.tree_util.tree_map(lambda a: a[:k], t)
        return head(x), head(f), head(e), x[k:], f[k:]

    def start(self, x, f, e) -> State:
        _, e = self._unwrap(x, e)  # x: the initial individuals, corrected by `initial`
        x, f, e, _, _ = self._split(x, f, e)
        return self.inner.start(x, f, e)

    def propose(self, key: PRNGKeyArray, state: State, problem: Problem):
        k_step, k_redraw = jr.split(key)
        trials, aux = self.inner.propose(k_step, state, problem)
        if self.redraw:
            new = _random_perms(k_redraw, self.n, self.redraw, trials.dtype)
            trials = jnp.concatenate([trials, new])
        return trials, aux

    def accept(self, state: State, x, f, e, aux, problem: Problem) -> tuple[State, Info]:
        x, e = self._unwrap(x, e)
        x, f, e, new, new_f = self._split(x, f, e)
        state, info = self.inner.accept(state, x, f, e, aux, problem)
        if not self._selects:
            state = _write_back(state, self.n)
        if self.redraw:
            state = _replace_duplicates(state, new, new_f)
            info = eqx.tree_at(lambda i: i.best_f, info, state.best_f)
        return state, info


class _RuleTwoTable(_RuleTwo):
    """:class:`_RuleTwo` whose batch evaluation takes separation from a :class:`_SepTable`
    (:func:`_table_totals`: the same fitness as ``_fitness``, looked up).

    ``strict=False`` (a fusable inner solver only, see :func:`_de_perm`): the evaluation has no
    fallback (:func:`_table_totals`' ``strict``), and the state's ``extra`` is ``(the inner
    solver's extra, missed)``, ``missed`` a bool scalar: some batch was not found in the table
    (the run is then meaningless and must be repeated strictly)."""

    table: _SepTable = None
    strict: bool = eqx.field(static=True, default=True)

    def evaluate(self, problem: Problem, x):
        if problem.fn is not _fitness:
            return super().evaluate(problem, x)
        perms = jax.vmap(lambda c: decode(c, self.n))(x)
        out = _table_totals(problem.args, self.table, perms, self.strict)
        f, found = (out, None) if self.strict else out
        f = f.astype(x.dtype)  # as `evaluate`: non-finite values count as +inf
        return where(jnp.isfinite(f), f, jnp.inf), self._wrap(perms, x.dtype, found)

    def _inner(self, state: State) -> State:
        return state if self.strict else eqx.tree_at(lambda s: s.extra, state, state.extra[0],
                                                     is_leaf=lambda v: v is None)

    def _mark(self, state: State, found, missed) -> State:
        if self.strict:
            return state
        missed = missed | (False if found is None else ~found)
        return State(state.population, state.fitness, state.best_x, state.best_f,
                     state.generation, (state.extra, jnp.asarray(missed)))

    def start(self, x, f, e) -> State:
        _, found = self._unwrap(x, e)
        return self._mark(super().start(x, f, e if self.strict else self._wrap_none(e)),
                          found, False)

    def propose(self, key: PRNGKeyArray, state: State, problem: Problem):
        return super().propose(key, self._inner(state), problem)

    def accept(self, state: State, x, f, e, aux, problem: Problem) -> tuple[State, Info]:
        if self.strict:
            return super().accept(state, x, f, e, aux, problem)
        _, found = self._unwrap(x, e)
        new, info = super().accept(self._inner(state), x, f, self._wrap_none(e), aux, problem)
        return self._mark(new, found, state.extra[1]), info

    def _wrap_none(self, e):
        # ``e`` with the inner extra (here `found`) dropped: the codes kept where `_selects`.
        return (e[0], None) if self._selects and isinstance(e, tuple) else None


# --------------------------------------------------------------------------- local search


@functools.cache
def _moves(n: int) -> np.ndarray:
    """Index maps of every swap of two positions and every rotation of three, ``[K, n]``.

    A move ``sigma`` turns ``perm`` into ``perm[sigma]``. ``K = C(n, 2) + 2 C(n, 3)``; built
    with numpy (no Python loop over the moves).
    """
    i, j = np.triu_indices(n, 1)
    swaps = np.tile(np.arange(n, dtype=np.int32), (i.size, 1))
    r = np.arange(i.size)
    swaps[r, i], swaps[r, j] = j, i
    a, b, c = np.nonzero(
        (np.arange(n)[:, None, None] < np.arange(n)[None, :, None])
        & (np.arange(n)[None, :, None] < np.arange(n)[None, None, :])
    )
    rots = np.tile(np.arange(n, dtype=np.int32), (2 * a.size, 1))
    r = np.arange(a.size)
    rots[r, a], rots[r, b], rots[r, c] = b, c, a
    r2 = r + a.size
    rots[r2, a], rots[r2, b], rots[r2, c] = c, a, b
    table = np.concatenate([swaps, rots]).astype(np.int32)
    table.setflags(write=False)
    return table


def _rows_total(p: AssignProblem, cand, perm, sched: Schedule, dist, pos, kmax: int):
    """Exact Eq. (11) total of ``cand`` given the pair distances ``dist`` of ``perm``.

    Only the rows of the UAVs whose route or timing differ between ``perm`` and ``cand`` are
    recomputed (at most ``kmax``: the moved UAVs plus those the order constraints delay).
    """
    s = schedule(p, cand)
    base = _base(p, cand, s)
    changed = (cand != perm) | (s.wait != sched.wait) | (s.flight_time != sched.flight_time)
    idx = jnp.argsort(~changed, stable=True)[:kmax]
    times = _lattice(p, s)
    pos = pos.at[:, :, idx].set(_positions(p, cand, s, times, idx))
    rows = _rows(p, cand, s, times, pos, idx)
    d2 = dist.at[idx].set(rows).at[:, idx].set(rows.T)
    n_sep = jnp.sum(jnp.triu(d2 < p.min_sep, 1), dtype=jnp.int32)
    return _total(p, base, s, base.count + n_sep)


def _branch_and_bound(lb, score, best_f, best_i, chunk: int, max_chunks: int, current=None,
                      flagged: bool = False, extra: int = 0):
    """Score candidates in increasing order of their lower bound ``lb``, a chunk at a time,
    until the next bound exceeds the best score found (or ``max_chunks`` chunks).

    ``score(ids) -> [chunk]`` totals of the candidates ``ids``. Ties between equal totals go
    to the smaller candidate index. Returns ``(best_f, best_i, chunks_scored)``.

    With ``current`` (a bool scalar), when it is True a first pass scores ``score(-1s)``
    (id -1: the incumbent, whose total then replaces ``best_f``) before the candidates,
    with the same compiled ``score``; returns ``(best_f, best_i, chunks_scored, incumbent's
    total)``. The local search with the separation table takes its incumbent's total so,
    instead of tracing one more copy of Eq. (11).

    With ``flagged``, ``score(ids)`` returns ``(totals, found)`` (:func:`_table_totals`
    without its fallback) and the result gets one more element: whether every pass's
    ``found`` was True.

    With ``extra = E > 0`` (at most ``chunk``), ``score(ids)`` returns ``(totals, counts)``
    (violation counts; ``((totals, counts), found)`` when ``flagged``), and a first pass
    scores ids ``-1 .. -chunk`` (id ``-1 - e``: the caller's ``e``-th extra permutation) with
    the same compiled ``score``, taking no part in the search (the best found is as without
    it); returns ``(best_f, best_i, chunks_scored, best's count, the extras' totals [E] and
    counts [E])`` (+ found): `fdsjax._plan._assign_stage` scores its other methods so,
    instead of tracing one more copy of Eq. (11). Not with ``current``.
    """
    k = lb.shape[0]
    if extra and (current is not None or extra > chunk):
        raise ValueError(f"extra={extra}: at most chunk={chunk}, and not with current")
    n_chunks = -(-k // chunk)
    order = jnp.argsort(lb, stable=True)
    pad = n_chunks * chunk - k
    order = jnp.concatenate([order, jnp.zeros(pad, order.dtype)])
    lb_sorted = jnp.concatenate([lb[order[:k]], jnp.full(pad, jnp.inf, lb.dtype)])
    real = jnp.arange(n_chunks * chunk) < k

    def cond(c):
        i, f = c[0], c[1]
        nxt = lb_sorted[clip(i * chunk, 0, n_chunks * chunk - 1)]
        go = (i < min(n_chunks, max_chunks)) & (nxt <= f)
        return go if current is None and not extra else go | (i < 0)

    def body(c):
        i, f, b = c[:3]
        at = jnp.maximum(i, 0) * chunk
        ids = jax.lax.dynamic_slice(order, (at,), (chunk,))
        ok = jax.lax.dynamic_slice(real, (at,), (chunk,))
        if current is not None:
            first = i < 0
            ids = where(first, -1, ids)
            ok = ok | first
        if extra:  # the first pass: the extras (ids -1 - e), apart from the search
            first = i < 0
            ids = where(first, -1 - jnp.arange(chunk, dtype=ids.dtype), ids)
            ok = ok & ~first
        got = score(ids)
        if flagged:
            got, found = got
        if extra:
            got, cnt = got
        tot = where(ok, got, jnp.inf)
        m = jnp.min(tot)
        j = jnp.min(where(tot == m, ids, k))
        take = (m < f) | ((m == f) & (j < b))
        if extra:
            take &= ~first
        f2, b2 = where(take, m, f), where(take, j, b)
        if extra:
            at_j = jnp.argmin(where(tot == m, ids, k))  # j's place in the chunk
            new = (i + 1, f2, b2, where(take, cnt[at_j], c[3]),
                   where(first, got[:extra], c[4]), where(first, cnt[:extra], c[5]))
        elif current is None:
            new = (i + 1, f2, b2)
        else:
            new = (i + 1, where(first, tot[0], f2), where(first, b, b2),
                   where(first, tot[0], c[3]))
        return new + ((c[-1] & found,) if flagged else ())

    init = (jnp.array(0), best_f, best_i)
    if current is not None:
        init = (where(current, -1, 0), best_f, best_i, best_f)
    if extra:
        init = (jnp.array(-1), best_f, best_i, jnp.array(0, jnp.int32),
                jnp.zeros(extra, lb.dtype), jnp.zeros(extra, jnp.int32))
    if flagged:
        init = init + (jnp.array(True),)
    out = jax.lax.while_loop(cond, body, init)
    if extra:
        return out[1], out[2], out[0], out[3], out[4], out[5], *out[6:]
    return ((out[1], out[2], out[0]) + ((out[3],) if current is not None else ())
            + ((out[-1],) if flagged else ()))


def _light(p: AssignProblem, perm):
    """``(total, schedule, pair distances)`` of ``perm``: what a local-search round needs."""
    sched = schedule(p, perm)
    base = _base(p, perm, sched)
    viol, dist, _ = _separation(p, perm, sched, with_time=False)
    count = base.count + jnp.sum(jnp.triu(viol, 1), dtype=jnp.int32)
    return _total(p, base, sched, count), sched, dist


def _local_search_perm(problem: AssignProblem, perm, rounds: int, chunk: int = 64,
                       max_candidates: int = 4096, table: _SepTable | None = None,
                       strict: bool = True):
    """Best-improvement local search over swaps and 3-rotations, at most ``rounds`` moves.

    Each round bounds every move by Eq. (11) without separation (:func:`_bound`, cheap and
    vectorised), then scores moves exactly in increasing order of that bound, re-computing
    only the moved UAVs' separation rows (:func:`_rows_total`), until the bound exceeds the
    best total found or ``max_candidates`` moves were scored. The best move is re-scored in
    full and taken if it lowers the total. With a separation ``table`` (:func:`_sep_table`)
    every total is :func:`_table_totals`' instead (the same numbers, looked up). Returns
    ``(perm, moves_taken)`` (the caller scores the result, so a stage that runs several
    methods evaluates them all in one batch). ``strict=False`` with a table: its lookups have
    no fallback, and the result is ``(perm, moves_taken, found)``, ``found`` a bool scalar:
    every lookup was found (else the result must be discarded and the search run strictly).
    """
    p = problem
    n = p.n
    perm = jnp.asarray(perm, jnp.int32)
    flagged = table is not None and not strict
    if n < 2 or rounds == 0:
        return (perm, jnp.array(0)) + ((jnp.array(True),) if flagged else ())
    moves = jax.lax.optimization_barrier(jnp.asarray(_moves(n)))
    k = moves.shape[0]
    kmax = min(n, 3 + p.order.shape[0])
    chunk = min(chunk, k)
    max_chunks = max(1, max_candidates // chunk)
    bound = jax.vmap(lambda q: _bound(p, q))

    def bounds(cands):
        if k > 8192:  # bound memory: K x N x 6 values per candidate
            return _batched_map(lambda x: _bound(p, x), cands, 2048)
        return bound(cands)

    def cond(c):
        return (c[0] < rounds) & c[-1]

    if table is not None:
        # Every total from one traced `_table_totals` (the branch and bound's): the first
        # round's pass over the incumbent gives its total, and a move's is the one the
        # branch and bound scored (`_branch_and_bound`'s `current`).
        def body_t(c):
            r, q, total, found, _ = c
            cands = q[moves]
            ext = jnp.concatenate([cands, q[None]])  # id -1: the incumbent

            def score(ids):
                return _table_totals(p, table, ext[where(ids < 0, k, ids)], strict)

            f, b, _, cur, *got = _branch_and_bound(bounds(cands), score, total, jnp.array(k),
                                                   chunk, max_chunks, current=r == 0,
                                                   flagged=flagged)
            better = (b < k) & (f < cur)
            new = cands[jnp.minimum(b, k - 1)]
            return (r + better.astype(r.dtype), where(better, new, q),
                    where(better, f, cur), found & got[0] if flagged else found, better)

        dtype = p.length.dtype
        out = jax.lax.while_loop(cond, body_t, (jnp.array(0), perm, jnp.array(jnp.inf, dtype),
                                                jnp.array(True), jnp.array(True)))
        return (out[1], out[0]) + ((out[3],) if flagged else ())

    light = functools.partial(_light, p)

    def body(c):
        r, q, total, sched, dist, _ = c
        cands = q[moves]
        lb = bounds(cands)
        pos = _positions(p, q, sched, _lattice(p, sched), jnp.arange(n))

        def score(ids):
            return jax.vmap(lambda x: _rows_total(p, x, q, sched, dist, pos, kmax))(cands[ids])

        _, b, _ = _branch_and_bound(lb, score, total, jnp.array(k), chunk, max_chunks)
        new = cands[jnp.minimum(b, k - 1)]
        new_total, new_sched, new_dist = light(new)
        better = (b < k) & (new_total < total)
        pick = functools.partial(jax.tree_util.tree_map, lambda x, y: where(better, x, y))
        return (r + better.astype(r.dtype), pick(new, q), pick(new_total, total),
                pick(new_sched, sched), pick(new_dist, dist), better)

    init = (jnp.array(0), perm, *light(perm), jnp.array(True))
    out = jax.lax.while_loop(cond, body, init)
    return out[1], out[0]


def _local_search(problem: AssignProblem, perm, rounds: int, **kw):
    """:func:`_local_search_perm`, its result scored: ``(AssignResult, moves_taken)``."""
    q, r = _local_search_perm(problem, perm, rounds, **kw)
    return _evaluate(problem, q), r


def improve_assignment(
    problem: AssignProblem, perm: Int[Array, " N"], *, rounds: int = 32
) -> AssignResult:
    """Improve an assignment by local search (swaps of two UAVs' mission points, rotations
    of three), up to ``rounds`` improving moves; stops at a local optimum.

    Moves are scored exactly by Eq. (11), incrementally (a move re-computes only the
    separation rows of the UAVs it changes), in increasing order of a cheap lower bound, so
    most of the ``C(N, 2) + 2 C(N, 3)`` moves of a round are never scored in full. The result
    is never worse than ``perm``.
    """
    if not isinstance(problem, AssignProblem):
        raise ValueError(f"problem must be an AssignProblem, got {type(problem).__name__}")
    _check_perm(perm, problem.n)
    if isinstance(rounds, bool) or not isinstance(rounds, (int, np.integer)) or rounds < 0:
        raise ValueError(f"rounds must be an int >= 0, got {rounds!r}")
    return _improve_jit(problem, jnp.asarray(perm, jnp.int32), int(rounds))


@eqx.filter_jit
def _improve_jit(problem, perm, rounds: int):
    return _local_search(problem, perm, rounds)[0]


@eqx.filter_jit
def _finish(problem: AssignProblem, perm, polish: int):
    return _local_search(problem, perm, polish)[0]


def solve_assignment(
    problem: AssignProblem,
    solver: AbstractSolver,
    *,
    key: PRNGKeyArray,
    generations: int,
    write_back: bool = True,
    polish: int = 0,
    seed: Int[Array, " N"] | None = None,
    redraw: bool = True,
) -> tuple[AssignResult, Float[Array, " G"]]:
    """Search the assignment with a DE solver over real codes (Section 4.2, Rules 1-2).

    Each individual is ``N`` real codes in ``[-0.5, N - 0.5]`` (:func:`code_bounds`); its
    fitness is Eq. (11) of the permutation :func:`decode` gives (Rule 1, the mutated gene
    keeping its value). With ``write_back`` (Rule 2), after initialisation and after every
    generation the population's codes are replaced by the codes of their corrected
    permutations, so invalid codes no longer take part in the mutation (the DE API has no
    write-back hook; a thin solver wrapper does it between generations). With ``redraw``
    (not in the paper) the wrapper then replaces individuals that repeat an earlier one's
    permutation by random permutations (at most a fifth of the population per generation,
    each evaluated), so the population does not collapse onto one permutation. ``seed``
    (e.g. :func:`assignment_seed`'s) replaces the first initial individual. The best
    individual, decoded, is the result.

    ``polish > 0`` (not in the paper) then improves that permutation by local search
    (:func:`improve_assignment`, at most ``polish`` moves).

    ``jax.vmap`` over ``key`` (or over solver hyperparameters, or problems) runs several
    searches at once.

    Args:
        problem: the :class:`AssignProblem`.
        solver: a DE solver (``ADEA``, ``DE``) from :mod:`fdsjax._de`.
        key: a PRNG key.
        generations: number of generations ``G >= 1``.
        write_back: apply Rule 2 (default ``True``).
        polish: maximum number of local-search moves after the DE (default 0: the DE alone).
        seed: ``[N]`` a permutation put into the initial population, or ``None``.
        redraw: redraw duplicated permutations (default ``True``; ``False``: the paper's DE).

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
    if seed is not None:
        _check_perm(seed, n)
        seed = jnp.asarray(seed, jnp.int32)
    if n < 2:  # one UAV, one mission point: nothing to search
        if (
            isinstance(generations, bool)
            or not isinstance(generations, (int, np.integer))
            or generations < 1
        ):
            raise ValueError(f"generations must be an int >= 1, got {generations!r}")
        result = evaluate_assignment(problem, jnp.zeros(1, jnp.int32))
        return result, jnp.full(int(generations), result.total)
    if not write_back and (seed is not None or redraw):
        raise ValueError("seed and redraw need write_back=True (they act on corrected codes)")
    perm, history, _ = _de_perm(problem, solver, key, generations, seed,
                                write_back=write_back, redraw=redraw)
    return _finish(problem, perm, int(polish)), history


def _de_perm(problem: AssignProblem, solver: AbstractSolver, key, generations: int, seed=None,
             *, write_back: bool = True, redraw: bool = True, table: _SepTable | None = None,
             strict: bool = True):
    """:func:`solve_assignment`'s DE (Rule 2 write-back, duplicates redrawn, optional seed),
    unscored: ``(best permutation, history, found)``; ``N >= 2``. Separation comes from
    ``table`` when given (:func:`_sep_table`, the same fitness), else from :func:`_maybe_table`.
    ``strict=False``: the table's lookups have no fallback, and ``found`` (a bool scalar) says
    whether every batch was found (else the result must be discarded); with ``strict``, or
    without a table or a fusable solver, ``found`` is True."""
    n = problem.n
    lower, upper = code_bounds(n)
    if table is None and write_back:
        table = _maybe_table(problem)
    redraws = max(1, solver.population // 5) if redraw else 0
    if not write_back:
        run = solver
    elif table is None:
        run = _RuleTwo(solver, n, redraws, seed)
    else:
        # Without the fallback only where `solve` fuses the passes (the wrapper's start,
        # propose and accept carry the flag; `init`/`step` never use the table).
        run = _RuleTwoTable(solver, n, redraws, seed, table, strict or not solver.fusable)
    sol = solve(run, Problem(_fitness, lower, upper, problem), key=key, generations=generations)
    found = jnp.array(True)
    if isinstance(run, _RuleTwoTable) and not run.strict:
        found = ~sol.state.extra[1]
    return decode(sol.best_x, n), sol.history, found


# --------------------------------------------------------------------------- seed and bound


def _pair_penalty_counts(problem: AssignProblem) -> np.ndarray:
    """``[N, M]`` constraints pair (i, j) breaks whatever the rest of the team does: range
    (C1), payload (C4), path (C7), flight time when even the top speed breaks it (C3), and a
    placeholder's N - 1 separations (a pair outside ``routes``, see `_base`)."""
    d = np.asarray(problem.length, np.float64)
    c = (d > np.asarray(problem.max_range)[:, None]).astype(np.int64)
    c += np.asarray(problem.need)[None, :] > np.asarray(problem.capacity)[:, None]
    c += ~np.asarray(problem.path_ok)
    c += d / np.asarray(problem.vmax)[:, None] > np.asarray(problem.max_time)[:, None]
    if problem.routes is not None:  # a placeholder's N - 1 unjudged separations (`_base`)
        n, m = d.shape
        on = np.zeros((n, m), bool)
        on[np.arange(n)[:, None], np.asarray(problem.routes)] = True
        c += (n - 1) * ~on
    return c


@functools.cache
def linear_sum_assignment():
    """scipy's ``linear_sum_assignment`` (the function itself, the same results), without
    importing ``scipy.optimize``.

    That package's import pulls in scipy.linalg, scipy.sparse and scipy.fft: 0.5-1 s of CPU
    on every ``fdsjax run`` (most of a second run's scenario load), where the solver itself
    is one compiled module, ``scipy/optimize/_lsap`` (numpy only), which ``scipy.optimize``
    re-exports. That module is loaded alone from scipy's folder; where it is not found or
    does not load, the public import is used.
    """
    import importlib.machinery
    import importlib.util
    import sys

    mod = sys.modules.get("scipy.optimize._lsap")
    if mod is None:
        try:
            spec = importlib.util.find_spec("scipy")  # locates scipy, imports nothing
            for folder in spec.submodule_search_locations or ():
                for suffix in importlib.machinery.EXTENSION_SUFFIXES:
                    path = Path(folder) / "optimize" / f"_lsap{suffix}"
                    if path.is_file():
                        lsap = importlib.util.spec_from_file_location(
                            "scipy.optimize._lsap", path)
                        mod = importlib.util.module_from_spec(lsap)
                        lsap.loader.exec_module(mod)
                        break
                if mod is not None:
                    break
        except Exception:  # noqa: BLE001 (another scipy layout: the public import below)
            mod = None
    fn = getattr(mod, "linear_sum_assignment", None)
    if fn is None:
        from scipy.optimize import linear_sum_assignment as fn
    return fn


def assignment_seed(problem: AssignProblem) -> dict:
    """The optimal assignment of the pair-separable part of Eq. (11), and lower bounds.

    Host-side (scipy's ``linear_sum_assignment``, exact, ``O(N^3)``) on the cost
    ``mu d(i, j) + tau violation c(i, j)``, where ``c`` counts the constraints a pair breaks
    on its own (:func:`_pair_penalty_counts`). Since the remaining terms (the time term,
    order and separation violations) are >= 0, ``lower_bound`` = that optimum + ``lam`` x
    the smallest possible ``max_i t_i`` (every UAV flies at least ``min_j d(i, j) / vmax_i``)
    is a lower bound of Eq. (11); ``distance_lower_bound`` (the assignment minimising the
    summed distance alone) bounds the distance term.

    Returns:
        dict with ``perm`` (``[N]`` int numpy array, the seed), ``lower_bound``,
        ``distance_lower_bound``.
    """
    lsa = linear_sum_assignment()
    p = problem
    d = np.asarray(p.length, np.float64)
    mu, lam = float(p.mu), float(p.lam)
    pen = float(p.tau) * float(p.violation) * _pair_penalty_counts(p)
    rows, perm = lsa(mu * d + pen)
    sep_part = float(np.sum((mu * d + pen)[rows, perm]))
    t_min = d / np.asarray(p.vmax, np.float64)[:, None]
    time_lb = max(float(np.max(np.min(t_min, axis=1))), 0.0)
    r2, c2 = lsa(d)
    return {
        "perm": perm.astype(np.int32),
        "lower_bound": sep_part + lam * time_lb,
        "distance_lower_bound": float(np.sum(d[r2, c2])),
    }


# --------------------------------------------------------------------------- enumeration


@functools.cache
def _permutation_table(n: int) -> np.ndarray:
    table = np.array(list(itertools.permutations(range(n))), dtype=np.int32).reshape(-1, n)
    table.setflags(write=False)
    return table


def _exact_perm(problem: AssignProblem, table, chunk: int,
                sep: _SepTable | _TimedTable | None = None, strict: bool = True, extra=None):
    """The optimal permutation of ``table`` (branch and bound, see :func:`exact_assignment`;
    with a separation table ``sep`` (either kind), totals from :func:`_table_totals`, the same
    numbers). ``strict=False`` with ``sep``: ``(perm, found)``, the lookups without their
    fallback (:func:`_table_totals`), ``found`` whether every one was found.

    ``extra`` ([E, N] permutations, ``N >= 2``, ``E <= chunk``): the result is ``(MethodScore
    of the optimum, MethodScore of the extras (batched), found)``, the extras scored by the
    branch and bound's own compiled scoring in a pass of their own (`_branch_and_bound`'s
    ``extra``; their totals and counts are `_method_scores`' numbers), the optimum the same."""
    # Not a foldable constant even when this runs inside a caller's jit: XLA would otherwise
    # spend minutes constant-folding the N! table's argsorts.
    table = jax.lax.optimization_barrier(table)
    k = table.shape[0]
    lb = _batched_map(lambda q: _bound(problem, q), table, min(k, 8192))
    flagged = sep is not None and not strict
    if extra is not None:
        e = extra.shape[0]
        chunk = min(chunk, k)

        def scores(ids):
            rows = where((ids < 0)[:, None], extra[clip(-1 - ids, 0, e - 1)],
                             table[clip(ids, 0, k - 1)])
            if sep is None:
                tot, cnt, _ = _batch_scores(problem, None, rows)
                return tot, cnt
            tot, cnt, got = _table_scores(problem, sep, rows, strict)
            return ((tot, cnt), got) if flagged else (tot, cnt)

        f, b, _, cnt, e_tot, e_cnt, *found = _branch_and_bound(
            lb, scores, jnp.array(jnp.inf, lb.dtype), jnp.array(k), chunk, -(-k // chunk),
            flagged=flagged, extra=e)
        best = table[jnp.minimum(b, k - 1)]
        return (MethodScore(best, f, cnt), MethodScore(jnp.asarray(extra, jnp.int32), e_tot, e_cnt),
                found[0] if flagged else jnp.array(True))
    if sep is None:
        score = functools.partial(_batch_totals, problem)
    else:
        score = functools.partial(_table_totals, problem, sep, strict=strict)
    _, b, _, *found = _branch_and_bound(
        lb, lambda ids: score(table[ids]), jnp.array(jnp.inf, lb.dtype), jnp.array(k),
        min(chunk, k), -(-k // min(chunk, k)), flagged=flagged
    )
    best = table[jnp.minimum(b, k - 1)]
    return (best, found[0]) if flagged else best


#: Largest ``N!`` that :func:`_exact_all` scores in one batch (no branch and bound).
_DIRECT_MAX = 720


def _exact_all(problem: AssignProblem, table):
    """Every permutation of ``table`` ([K, N], :func:`_permutation_table`) scored in one batch,
    ``(results [K], index of the optimum)``: the same optimum as :func:`_exact_perm` (the first
    of equal totals in the table's order, as its branch and bound ties go), with one compiled
    Eq. (11) and no bound, sort or loop: for small ``N`` (``N! <= _DIRECT_MAX``), where the
    branch and bound's own program costs more to compile than scoring all ``N!``."""
    table = jax.lax.optimization_barrier(table)
    res = jax.vmap(lambda q: _evaluate(problem, q))(table)
    return res, jnp.argmin(where(jnp.isnan(res.total), jnp.inf, res.total))


def _exact(problem: AssignProblem, table, chunk: int):
    return _evaluate(problem, _exact_perm(problem, table, chunk))


_exact_jit = eqx.filter_jit(_exact)


def exact_assignment(problem: AssignProblem, *, chunk: int = 256) -> AssignResult:
    """The optimal assignment over all ``N!`` permutations (``N <= 8``), exactly.

    Branch and bound: every permutation gets the cheap bound Eq. (11) without separation
    (schedule, per-UAV and order constraints; vectorised over the ``N!`` table); then
    permutations are scored in full in increasing order of that bound, ``chunk`` at a time,
    until the next bound exceeds the best total found. Since separation only adds to the
    total, no permutation left out can beat the result; ties go to the first permutation in
    lexicographic order.

    Args:
        problem: the :class:`AssignProblem`, ``N <= 8``.
        chunk: permutations scored in full at once (memory ~ ``chunk * N^2 * n_time``).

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
    return _exact_jit(problem, jnp.asarray(_permutation_table(n)), int(chunk))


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
    for i, j in np.argwhere(np.triu(v.pair_violated, 1)):
        out.append(
            {
                "constraint": "separation",
                "uav": int(i),
                "target": int(perm[i]),
                "value": float(v.pair_distance[i, j]),
                "limit": min_sep,
                "other_uav": int(j),
                "other_target": int(perm[j]),
                "time": float(v.pair_time[i, j]),
            }
        )
    return out
