"""Post-assignment refinement: each flown route re-fitted on a finer clamped cubic basis and polished on.

The pair search and the polish work on K key points: the flown curve is the clamped cubic
B-spline of C = K + 3 control points ``(U, Aux, k_1..k_K, T)``. Five key points cannot hug
the tangent arcs and lines of the shortest route around two or three obstacles (0.2-0.3 %
longer than it on the stress harness's single routes). After the assignment, `refine_routes`
takes the N flown routes only (N lanes, not N·M) and

1. writes each one exactly on the finer basis of ``C_f = factor · K + 3`` control points
   (`insertion_matrix`: the finer knot vector contains the coarse one, so the least-squares
   fit is knot insertion, the same curve to rounding); the second control point then lies
   on the segment U → Aux, so the route still leaves U toward the auxiliary point;
2. continues the polish's penalty descent (`fdsjax._polish._polish_one`: dense BFGS,
   continuation ``mu`` 1e2 → 1e7) on the ``factor · K`` free control points, with the
   turn limit at every vertex of the finer polygon and, in addition, over every window of
   ``factor`` consecutive vertices (the span of one coarse leg: the heading may change by
   at most ``max_turn_deg`` there, so the finer polygon turns no sharper than K key points
   could), and the terrain clearance also at 4 points inside every straight segment
   between samples (with a margin: the exact clearance between samples is the plan's gate);
3. keeps a refined route only where its JAX checks hold (`fdsjax._polish._checks`, the
   contract's tolerances) and it is shorter than the route it refines.

With ``starts_xy`` the descent also runs from other starts on the finer basis (`plan()`
passes the shortest 2-D routes of the best homotopy classes, `fdsjax._tangent.route_starts`,
where few pairs were searched: the polish picks its side on K key points, which may be the
longer one), and the shortest candidate that passes the checks is the route's.

`refine_assigned` (host) then judges the kept routes by the pipeline's own float64 checks
(`_routecheck.route_violations` on exact terrain clearance, the AGL band, threats, ceiling,
the turn at every vertex) and the window rule in float64, and gives the plan the refined
routes; `plan()` re-scores Eq. (11) on them (separation and timing on the fine grid) and
goes back to the unrefined routes if that finds more violations. Routes not refined are
written with their knot-inserted control points (the same curve), so every route of a plan
has ``C_f`` control points.
"""

from __future__ import annotations

import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._contract import ANGLE_TOL_DEG, length_slack
from ._domain import control_points
from ._pairs import PairsProblem, PairsSolution, pair_domains
from ._polish import _checks, _polish_one, airspace_limits
from ._routecheck import (
    plan_scale,
    route_bands,
    route_clearances,
    route_turns_deg,
    route_violations,
)
from ._spline import bspline_matrix
from ._xla import POLISH_OPTIONS, filter_jit, where

__all__ = ["Refined", "fine_count", "insertion_matrix", "refine_assigned", "refine_routes",
           "window_turn_deg"]


#: Descent steps of the refinement (``stages`` penalty levels of ``steps // stages``).
STEPS, STAGES = 200, 4
#: Where inside each straight segment between samples the descent also keeps the clearance.
_BETWEEN = (0.2, 0.4, 0.6, 0.8)
#: Their margin, in units of D: the exact clearance between these points may dip lower.
_LIFT = 2e-4


def fine_count(n_control: int, factor: int) -> int:
    """Control points of the refined basis: ``factor`` times the key points, plus U, Aux, T."""
    return (n_control - 3) * factor + 3


@functools.lru_cache(maxsize=32)
def insertion_matrix(n_control: int, n_fine: int) -> np.ndarray:
    """``[n_fine, n_control]`` float64 ``T`` with ``bspline(T @ P) == bspline(P)``.

    Requires ``(n_fine - 3) % (n_control - 3) == 0``: the finer clamped knot vector then
    contains every coarse knot, the coarse spline space lies in the finer one, and the least
    squares fit on dense samples is exact knot insertion (to float64 rounding).
    """
    if n_fine < n_control or (n_fine - 3) % (n_control - 3):
        raise ValueError(f"{n_fine} control points do not refine {n_control}")
    dense = 8 * n_fine
    t, *_ = np.linalg.lstsq(bspline_matrix(n_fine, dense), bspline_matrix(n_control, dense),
                            rcond=None)
    t[np.abs(t) < 1e-12] = 0.0
    t.flags.writeable = False
    return t


def _turn_angles(ctrl):
    """Heading change (radians) at each interior vertex of a polygon [C, 3], smooth at 0."""
    a, b = ctrl[1:-1] - ctrl[:-2], ctrl[2:] - ctrl[1:-1]
    cr = jnp.cross(a, b)
    na2, nb2 = jnp.sum(a * a, -1), jnp.sum(b * b, -1)
    s = jnp.sqrt(jnp.sum(cr * cr, -1) + 1e-12 * na2 * nb2 + 1e-30)
    return jnp.arctan2(s, jnp.sum(a * b, -1))


def _window_sums(x, w: int):
    c = jnp.concatenate([jnp.zeros(1, x.dtype), jnp.cumsum(x)])
    return c[w:] - c[:-w]


def window_turn_deg(ctrl, factor: int) -> np.ndarray:
    """Largest heading change over ``factor`` consecutive vertices of polygons [..., C, 3]
    (float64 degrees; ``factor = 1``: `route_turns_deg`)."""
    c = np.asarray(ctrl, np.float64)
    legs = np.diff(c, axis=-2)
    d1, d2 = legs[..., :-1, :], legs[..., 1:, :]
    turn = np.degrees(np.arctan2(np.linalg.norm(np.cross(d1, d2), axis=-1),
                                 np.sum(d1 * d2, axis=-1)))
    w = min(factor, turn.shape[-1])
    if w == 0:
        return np.zeros(turn.shape[:-1])
    cs = np.concatenate([np.zeros(turn.shape[:-1] + (1,)), np.cumsum(turn, axis=-1)], axis=-1)
    return (cs[..., w:] - cs[..., :-w]).max(axis=-1)


class Refined(eqx.Module):
    """The refinement of the N assigned routes (`refine_routes`).

    inserted: [N, C_f, 3] each route's control points after knot insertion (its own curve);
    candidate_ctrl / candidate: [N, C_f, 3] / [N, S, 3] the refined route; length /
    length_before: [N] flown length of the candidate and of the route; ok: [N] the candidate
    passed the JAX checks and is shorter. (The candidates' threat checks, `route_checks`, are
    `refine_assigned`'s, by `check_pairs`' program: no copy of them in this program.)
    """

    inserted: Float[Array, "N C 3"]
    candidate_ctrl: Float[Array, "N C 3"]
    candidate: Float[Array, "N S 3"]
    length: Float[Array, " N"]
    length_before: Float[Array, " N"]
    ok: Bool[Array, " N"]


@filter_jit(options=POLISH_OPTIONS)
def refine_routes(
    problem: PairsProblem,
    pairs: PairsSolution,
    perm,
    *,
    factor: int = 8,
    steps: int = STEPS,
    stages: int = STAGES,
    mu=(1e2, 1e7),
    margin: float = 2e-5,
    max_agl=jnp.inf,
    ceiling=jnp.inf,
    agl_bound: bool = False,
    starts_xy=None,
) -> Refined:
    """Refine the route of each UAV ``i`` to its mission point ``perm[i]`` (module docstring).

    Pure JAX, one vmapped descent over the N routes. ``factor``, ``steps`` and ``stages``
    are static; ``max_agl``, ``ceiling`` and ``agl_bound`` (the band's top bounded between
    samples too) as in `fdsjax.polish`. ``starts_xy``: optional ``[N, S, C_f - 3, 2]``
    horizontal control points of S more descents per route (at the knot-inserted route's
    heights; `fdsjax._tangent.route_starts`: the shortest 2-D routes of the best homotopy
    classes); the shortest candidate that passes the checks is the route's.
    """
    n = problem.n_uavs
    ii = jnp.arange(n)
    perm = jnp.asarray(perm)
    doms = jax.tree_util.tree_map(lambda x: x[ii, perm], pair_domains(problem))
    top = jnp.minimum(doms.ceiling, jnp.asarray(ceiling, doms.ceiling.dtype))
    doms = eqx.tree_at(lambda d: d.ceiling, doms, top)
    ctrl0 = pairs.control_points[ii, perm]
    traj0 = pairs.trajectory[ii, perm]
    c, s = ctrl0.shape[1], traj0.shape[1]
    cf = fine_count(c, factor)
    dtype = ctrl0.dtype
    ins = jnp.asarray(insertion_matrix(c, cf), dtype)
    basis = jnp.asarray(bspline_matrix(cf, s), dtype)
    terrain, threats, w = problem.terrain, problem.threats, problem.weights
    cos_lim = jnp.cos(jnp.pi - jnp.deg2rad(w.max_turn_deg))
    lim = jnp.deg2rad(w.max_turn_deg)
    max_agl = jnp.asarray(max_agl, dtype)
    mu0, mu1 = jnp.asarray(mu[0], dtype), jnp.asarray(mu[1], dtype)

    def one(dom, ctrl, traj, sxy=None):
        fine = jnp.matmul(ins, ctrl, precision=jax.lax.Precision.HIGHEST)
        fine = fine.at[0].set(ctrl[0]).at[-1].set(ctrl[-1])  # the ends exactly
        dom = eqx.tree_at(lambda d: d.aux, dom, fine[1])
        clear0 = traj[:, 2] - terrain.height(traj[:, :2])
        c_req = jnp.minimum(dom.min_clearance, clear0)
        D = jnp.linalg.norm(dom.target - dom.start) + 1e-6

        c_seg = jnp.minimum(c_req[:-1], c_req[1:])
        between = jnp.asarray(_BETWEEN, dtype)

        def extra(kp, mu):
            ctrl = control_points(dom, kp)
            ws = _window_sums(_turn_angles(ctrl), factor)
            v_turn = jnp.maximum(ws - lim + margin, 0.0)
            # The clearance between samples too (the route flies straight segments between
            # them; `_measures` sees the samples only): points inside every segment.
            tr = basis.astype(ctrl.dtype) @ ctrl
            pts = tr[:-1, None, :] + between[None, :, None] * (tr[1:] - tr[:-1])[:, None, :]
            ground = terrain.height(pts[..., :2].reshape(-1, 2)).reshape(pts.shape[:2])
            v_low = jnp.maximum(c_seg[:, None] + _LIFT * D - (pts[..., 2] - ground), 0.0) / D
            return D * mu * (jnp.sum(v_turn * v_turn) + jnp.sum(v_low * v_low))

        descend = lambda k0: _polish_one(
            k0, dom, basis, terrain, threats, cos_lim, max_agl, steps, mu0, mu1, 0.0, 0.0,
            margin, "bfgs", stages, c_req, extra=extra,
            bound=problem.geom.bound if agl_bound else None)
        check = lambda kp: _checks(kp, dom, basis, terrain, threats, c_req, w.max_turn_deg,
                                   max_agl)
        if sxy is None:
            ok, length, ctrl_r, traj_r, _ = check(descend(fine[2:-1]))
        else:  # more starts: the shortest candidate that passes the checks
            k0 = fine[2:-1]
            hz = jnp.broadcast_to(k0[None, :, 2:], sxy.shape[:2] + (1,))
            cands = jnp.concatenate([k0[None], jnp.concatenate([sxy.astype(dtype), hz], -1)])
            oks, lengths, ctrls, trajs, _ = jax.vmap(lambda k: check(descend(k)))(cands)
            b = jnp.argmin(where(oks, lengths, jnp.inf))
            ok, length, ctrl_r, traj_r = oks[b], lengths[b], ctrls[b], trajs[b]
        seg = traj[1:] - traj[:-1]  # the route's own length, measured as `_checks` does
        length0 = jnp.sum(jnp.sqrt(jnp.sum(seg * seg, axis=-1) + 1e-20))
        ok = ok & (length < length0) & jnp.all(jnp.isfinite(ctrl_r))
        return fine, ctrl_r, traj_r, length, ok

    args = (doms, ctrl0, traj0) + (() if starts_xy is None else (jnp.asarray(starts_xy),))
    fine, ctrl_r, traj_r, length, ok = jax.vmap(one)(*args)
    ok = ok & (length < pairs.length[ii, perm])
    return Refined(inserted=fine, candidate_ctrl=ctrl_r, candidate=traj_r, length=length,
                   length_before=pairs.length[ii, perm], ok=ok)


def flown_checks(scenario, pairs, perm, candidate=None):
    """`route_checks` of each UAV's flown route (``pairs.trajectory[i, perm[i]]``, or where
    given the candidates ``candidate`` [N, S, 3] in their pairs' places): host ``(radar
    [N, R], nofly [N, Z], zmax [N])``, by `check_pairs`' own program (`_pair_route_checks` on
    every pair's route: the [N, M] shapes it compiled for, through the stage cache), so
    neither the plan's check nor the refinement compiles a copy of it, and the numbers are
    the very ones `check_pairs` judged the pairs by."""
    from ._cache import stage_call
    from ._pairs import _pair_route_checks

    traj = np.asarray(pairs.trajectory)
    idx = (np.arange(traj.shape[0]), np.asarray(perm))
    if candidate is not None:
        traj = traj.copy()
        traj[idx] = candidate
    out = stage_call(_pair_route_checks, traj, scenario.threats())
    return tuple(np.asarray(a)[idx] for a in out)


def _refine_kwargs(scenario, factor, steps):
    return {"factor": factor, "steps": steps, **airspace_limits(scenario)}


def refine_assigned(scenario, problem, pairs, perm, *, factor: int, steps: int = STEPS,
                    compile_stage=None, starts_xy=None) -> tuple[dict | None, float, float]:
    """Refine the assigned routes and judge them by the pipeline's float64 checks (host).

    Returns ``(refined, compile_s, run_s)``; ``refined`` is None where nothing is refined (no
    route kept, or a route not refined whose knot-inserted polygon would break the turn
    limit its own polygon keeps), else a dict of host arrays: ``accepted`` [N],
    ``control_points`` [N, C_f, 3] (refined, or knot-inserted), ``trajectory`` [N, S, 3],
    ``length`` and ``length_before`` [N].
    """
    kw = _refine_kwargs(scenario, factor, steps)
    if starts_xy is not None:  # refine_routes' starts_xy
        kw["starts_xy"] = jax.device_put(np.asarray(starts_xy))
    perm = jax.device_put(np.asarray(perm, np.int32))  # jnp.asarray would compile a program
    t0 = time.perf_counter()
    run = (compile_stage(refine_routes, problem, pairs, perm, **kw) if compile_stage
           else refine_routes)
    t1 = time.perf_counter()
    r = jax.tree_util.tree_map(np.asarray, run(problem, pairs, perm, **kw))
    n = problem.n_uavs
    idx, pj = np.arange(n), np.asarray(perm)
    ok = r.ok.copy()
    if pairs.searched is not None:  # a placeholder is never refined
        ok &= np.asarray(pairs.searched)[idx, pj]
    old = np.asarray(pairs.trajectory)[idx, pj]
    lim = float(scenario.planner.max_turn_deg) + ANGLE_TOL_DEG
    if ok.any():
        terrain, air = scenario.terrain, scenario.airspace
        # The exact clearance between samples, never below the old route's where it is low
        # (as `_polish_stage` judges a polished route).
        c_new, c_old = route_clearances(r.candidate, terrain), route_clearances(old, terrain)
        need = np.minimum(float(air.min_clearance), c_old)
        scale = plan_scale(terrain, r.candidate, r.candidate_ctrl)
        ok &= c_new >= need - np.array([length_slack(x, scale) for x in need])
        # Every route-level check of the plan itself, on the candidates: none may fail.
        rd, nd, zmax = flown_checks(scenario, pairs, pj, r.candidate)
        band = route_bands(r.candidate, terrain, air.min_clearance, air.max_agl)
        viol = route_violations(
            scenario, pj, clearance=band["clearance"], clearance_limit=band["clearance_limit"],
            agl=band["agl"], agl_limit=band["agl_limit"], turn=route_turns_deg(r.candidate_ctrl),
            radar_distance=rd, nofly_distance=nd, max_z=zmax, scale=scale)
        ok &= ~np.isin(idx, sorted({int(v["uav"]) for v in viol if "uav" in v}))
        ok &= window_turn_deg(r.candidate_ctrl, factor) <= lim
    out = None
    # A route not refined keeps its curve, written on the finer basis: that polygon must
    # keep the turn limit wherever the route's own polygon did.
    own = route_turns_deg(np.asarray(pairs.control_points)[idx, pj]) <= lim
    if ok.any() and not np.any(~ok & own & (route_turns_deg(r.inserted) > lim)):
        out = {
            "accepted": ok,
            "control_points": np.where(ok[:, None, None], r.candidate_ctrl, r.inserted),
            "trajectory": np.where(ok[:, None, None], r.candidate, old),
            "length": np.where(ok, r.length, r.length_before),
            "length_before": r.length_before,
        }
    return out, t1 - t0, time.perf_counter() - t1
