"""Gradient polish: after the DE, shorten every pair's flown route by BFGS, all pairs in one vmapped call.

The DE (Section 4) searches key points in their feasible boxes on the paper's path cost.
It ends near a good route, not at the shortest flyable one. `polish` takes each pair's best
key points and descends, jitted, over all N·M pairs in one call (or the pairs ``ids`` names;
`plan` polishes only those an assignment may fly above 64 pairs, `fdsjax._plan`), and
several starts per pair, on a smooth penalty version
of the question a plan must answer: *how short can the flown route be while it keeps every
route constraint?*

    J(k) = L(k) / D + mu(t) · P(k)        (D = |T − U|, dimensionless)

* ``L``: the flown length, the polyline through the trajectory samples of the report basis
  (exactly the length plan.json states and the assignment's Eq. 11 sums);
* ``P``: squared violations, each divided by D, with a small safety margin ``m``:
  radars ``(R(1+m) − d_seg)₊`` for the exact 3-D distance of every trajectory *segment* to
  the centre (the measure the route checks use); no-fly zones ``min((R(1+m) − dₕ)₊,
  (h + mD − z_min)₊)`` per segment (horizontal distance to the axis, lowest point: a
  segment may pass beside or above); terrain ``(c_req + mD − clearance)₊`` at each sample,
  ``c_req = min(min_clearance, the DE route's own clearance there)`` so that a ground
  take-off is not penalised; the AGL band's top ``(clearance − max_agl + mD)₊`` when the
  scenario has one, at each sample and (``agl_bound``, `plan`'s setting then) on every
  straight segment but the end ones by a sound bound from the terrain's range tables
  (`_agl_segments`: the gate judges the band between samples exactly); the ceiling ``(z − ceiling + mD)₊``; the turn limit on the control
  polygon ``(cos α − cos α_lim + m)₊`` (the soft turn limit);
* continuation: ``mu`` grows geometrically from ``mu0`` to ``mu1`` over `stages` restarts,
  so the penalties tighten toward the exact constraints and the route settles within the
  margin.

**The descent** (default ``method="bfgs"``): dense BFGS on the 3K key-point coordinates
(in units of D), restarted at each penalty level, with a line search of fixed shape: every
trial step ``alpha · d`` of ``_ALPHAS`` is evaluated at once and the lowest wins (none lower:
a steepest-descent restart with shorter steps). No while loop, so every pair and every
start is one lane of a ``vmap``. (optax's L-BFGS with its zoom line search, ``"lbfgs"``, is
a while loop per step: batched, every lane runs as long as the slowest, so it runs pair
after pair; measured slower, kept for comparison. ``"adam"``: optax Adam.)

**Coarse to fine** (``coarse=n``, off by default): the continuation runs on the polyline
through n evenly spaced report samples (the descent's cost grows faster than linearly in the
samples), then the ``keep`` starts lowest on that cost get ``refine`` more steps at the last
penalty weight on all the report's samples. The checks below are always on all of them.

**Starts** per pair: the DE's key points, ``starts - 1`` straight lines A → T shifted
across the track, and with ``sides > 0`` the 2**sides left/right combinations around the
obstacles nearest the line (`_side_starts`): a descent keeps the side of each obstacle it
starts on, so these reach the routes of other homotopy.

**Never worse.** The polished route of a pair is accepted only where the checks on its
flown trajectory hold: radar and no-fly distances (exact on the segments, as
``_routecheck.route_checks``), terrain clearance at the samples, the AGL band, the ceiling,
the turn limit, all with the plan contract's tolerances, and only where it is shorter than
the DE's route (or the DE's route failed those checks). Elsewhere the DE's route stands.
`plan()` adds the exact float64 terrain clearance between samples (``route_clearances``)
before it uses a polished route.

Pure JAX (no host callbacks): `polish` works under a caller's ``jit`` and ``vmap``, and
its output is differentiable in the scenario's leaves (threat positions, radii) wherever
the descent is (the accept test is a ``where``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._contract import ANGLE_TOL_DEG, REL_TOL
from ._domain import control_points, turn_cosines
from ._pairs import PairsProblem, PairsSolution, pair_domains
from ._path_cost import path_terms
from ._xla import POLISH_OPTIONS, clip, filter_jit, where

__all__ = ["PolishInfo", "polish", "polish_cost"]


class PolishInfo(eqx.Module):
    """What the polish did, per pair [N, M].

    accepted: the polished route replaced the DE's; length_before / length_after: flown
    length of the DE's route and of the candidate (accepted or not); checks_ok: the
    candidate passed the checks (module docstring); violation: its largest remaining
    penalty violation (dimensionless, /D); polished: the polish ran on the pair (``ids``,
    the pairs searched, or all; elsewhere the other fields are the input route's, not
    accepted).
    """

    accepted: Bool[Array, "N M"]
    length_before: Float[Array, "N M"]
    length_after: Float[Array, "N M"]
    checks_ok: Bool[Array, "N M"]
    violation: Float[Array, "N M"]
    polished: Bool[Array, "N M"]


def _seg_point_dist(c, a, d):
    """Distance from point c to each segment a + t·d, t in [0, 1] (any dimension)."""
    dd = jnp.sum(d * d, axis=-1)
    t = jnp.sum((c - a) * d, axis=-1) / where(dd > 0, dd, 1.0)
    t = clip(where(dd > 0, t, 0.0), 0.0, 1.0)
    q = a + t[..., None] * d
    return jnp.sqrt(jnp.sum((q - c) ** 2, axis=-1) + 1e-20)


def _measures(kp, dom, basis, terrain, threats, c_req, max_agl, margin):
    """Length and the violation measures (all dimensionless: lengths / D) of key points kp."""
    ctrl = control_points(dom, kp)
    traj = basis.astype(ctrl.dtype) @ ctrl
    D = jnp.linalg.norm(dom.target - dom.start) + 1e-6
    a, d = traj[:-1], traj[1:] - traj[:-1]
    seg = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-20)
    length = jnp.sum(seg)
    m = margin

    def radar(c, r):
        return jnp.maximum(r * (1.0 + m) - _seg_point_dist(c, a, d), 0.0) / D

    def nofly(c, r, h):
        side = jnp.maximum(r * (1.0 + m) - _seg_point_dist(c, a[:, :2], d[:, :2]), 0.0)
        zmin = jnp.minimum(traj[:-1, 2], traj[1:, 2])
        over = jnp.maximum(h + m * D - zmin, 0.0)
        return jnp.minimum(side, over) / D

    v_radar = jax.vmap(radar)(threats.radar_center, threats.radar_radius)
    v_nofly = jax.vmap(nofly)(threats.nofly_center, threats.nofly_radius, threats.nofly_height)
    clear = traj[:, 2] - terrain.height(traj[:, :2])
    v_low = jnp.maximum(c_req + m * D - clear, 0.0) / D
    v_agl = jnp.maximum(clear - max_agl + m * D, 0.0) / D
    v_ceil = jnp.maximum(traj[:, 2] - dom.ceiling + m * D, 0.0) / D
    return ctrl, traj, length, clear, (v_radar, v_nofly, v_low, v_agl, v_ceil)


def _penalty(vs):
    return sum(jnp.sum(v * v) for v in vs)


#: Trial step lengths of the BFGS line search (all evaluated at once) and the first inverse
#: steepest-descent step (x is in units of D: a first step of 1e-2 D).
_ALPHAS = tuple(2.0 ** -k for k in range(-2, 10))
_H0 = 1e-2

#: Cross-track offsets (in units of D) of the straight-line starts after the DE's own.
_OFFSETS = (0.0, 0.25, -0.25, 0.5, -0.5, 0.1, -0.1)


def _agl_segments(traj, bound, max_agl, margin, D):
    """The AGL band's top between samples: for each straight segment of ``traj`` but the
    first and the last (their top is the endpoint's own height where that is higher), the
    violation ``(max(z_a, z_b) − min ground over the segment's box − max_agl + m·D)₊ / D``:
    a sound bound of its highest height above ground (z is linear along the segment; the
    ground's minimum over its horizontal box from `fdsjax._bound.TerrainBound`'s range
    tables, one lookup), as the search bounds the clearance (`fdsjax._path_cost`)."""
    a, b = traj[1:-2], traj[2:-1]
    lo = bound.min_over(jnp.minimum(a[:, 0], b[:, 0]), jnp.maximum(a[:, 0], b[:, 0]),
                        jnp.minimum(a[:, 1], b[:, 1]), jnp.maximum(a[:, 1], b[:, 1]))
    high = jnp.maximum(a[:, 2], b[:, 2]) - lo
    return jnp.maximum(high - max_agl + margin * D, 0.0) / D


def _objective(kp, dom, basis, terrain, threats, c_req, cos_lim, max_agl, margin, mu,
               bound=None):
    """The polish's smooth cost of key points kp, in length units: D · J (module docstring).
    ``bound`` (a `TerrainBound`, or None): the AGL band's top also between samples
    (`_agl_segments`)."""
    ctrl, traj, length, _, vs = _measures(kp, dom, basis, terrain, threats, c_req, max_agl,
                                          margin)
    turn = jnp.maximum(turn_cosines(ctrl) - cos_lim + margin, 0.0)
    D = jnp.linalg.norm(dom.target - dom.start) + 1e-6
    pen = _penalty(vs) + jnp.sum(turn * turn)
    if bound is not None:
        v = _agl_segments(traj, bound, max_agl, margin, D)
        pen = pen + jnp.sum(v * v)
    return length + D * mu * pen


def _side_starts(k0, dom, threats, sides: int):
    """Key points of 2**sides starts that pass each of the `sides` obstacles nearest the line.

    The obstacles are the radars (their horizontal disc) and the no-fly zones. Those whose
    centre lies closest to the line A → T, relative to their radius, each get a waypoint
    1.3 radii from the centre to its left or right of the line (every combination); the
    start's key points are spread evenly along the polyline A → waypoints (in along-track
    order) → T, at the DE's key-point heights. These are the routes of distinct homotopy a
    descent cannot reach from the DE's route (it keeps the side of each obstacle it starts on).
    """
    cs = jnp.concatenate([threats.radar_center[:, :2], threats.nofly_center], axis=0)
    rs = jnp.concatenate([threats.radar_radius, threats.nofly_radius])
    n_key = k0.shape[0]
    b = min(sides, cs.shape[0])
    if b == 0:
        return k0[None][:0]
    a2, t2 = dom.aux[:2], dom.target[:2]
    L = t2 - a2
    LL = jnp.linalg.norm(L) + 1e-9
    u = L / LL
    nrm = jnp.stack([-u[1], u[0]])
    rel = cs - a2
    t = rel @ u / LL
    e = rel @ nrm
    score = where((t > 0) & (t < 1), jnp.abs(e) / jnp.maximum(rs, 1e-9), jnp.inf)
    idx = jnp.argsort(score)[:b]
    tb, eb, rb = clip(t[idx], 0.02, 0.98), e[idx], rs[idx]
    signs = jnp.asarray([[1.0 if (c >> i) & 1 else -1.0 for i in range(b)] for c in range(2**b)],
                        k0.dtype)
    order = jnp.argsort(tb)
    frac = jnp.arange(1, n_key + 1, dtype=k0.dtype) / (n_key + 1)

    def one(sg):
        w = a2 + (tb * LL)[:, None] * u + (eb + sg * 1.3 * rb)[:, None] * nrm
        pts = jnp.concatenate([a2[None], w[order], t2[None]], axis=0)
        cum = jnp.concatenate([jnp.zeros(1, k0.dtype),
                               jnp.cumsum(jnp.linalg.norm(jnp.diff(pts, axis=0), axis=1))])
        at = frac * cum[-1]
        xy = jnp.stack([jnp.interp(at, cum, pts[:, 0]), jnp.interp(at, cum, pts[:, 1])], axis=1)
        return jnp.concatenate([xy, k0[:, 2:]], axis=1)

    return jax.vmap(one)(signs)


def _coarse_rows(n: int, coarse: int):
    """Indices of `coarse` of the report's n samples, evenly spaced, first and last kept."""
    if coarse < 2:
        raise ValueError(f"polish: coarse must be 0 (off) or at least 2 samples, got {coarse}")
    return np.unique(np.round(np.linspace(0, n - 1, min(coarse, n))).astype(np.int32))


def _c_req(kp0, dom, basis, terrain, threats):
    """Required clearance at each sample: min_clearance, or the DE route's own where lower."""
    _, _, _, clear0, _ = _measures(kp0, dom, basis, terrain, threats, 0.0, jnp.inf, 0.0)
    return jnp.minimum(dom.min_clearance, clear0)


def airspace_limits(scenario) -> dict:
    """``max_agl`` and ``ceiling`` of the scenario's ``[airspace]`` (inf where unset), as the
    float32 keyword arguments `polish` and `fdsjax._refine.refine_routes` take, and
    ``agl_bound`` (static): whether there is a band's top to bound between samples."""
    airspace = getattr(scenario, "airspace", None)
    max_agl = getattr(airspace, "max_agl", math.inf)
    # float32 scalars put on the device (``jnp.float32`` of a Python float compiles a program)
    put = lambda v: jax.device_put(np.float32(v))  # noqa: E731
    return {"max_agl": put(max_agl),
            "ceiling": put(getattr(airspace, "ceiling", math.inf)),
            "agl_bound": bool(math.isfinite(max_agl))}


def _polish_one(kp0, dom, basis, terrain, threats, cos_lim, max_agl, steps, mu0, mu1, lr0, lr1,
                margin, method, stages, c_req, extra=None, bound=None):
    """One descent of key points kp0 (module docstring). ``extra(kp, mu)``: an optional cost
    term (length units) added to `_objective` (`fdsjax._refine`'s windowed turn penalty);
    ``bound``: `_objective`'s (the AGL top between samples)."""
    D = jnp.linalg.norm(dom.target - dom.start) + 1e-6
    x0 = (kp0 - dom.start) / D

    def objective(x, mu):
        kp = dom.start + x * D
        f = _objective(kp, dom, basis, terrain, threats, c_req, cos_lim, max_agl, margin, mu,
                       bound)
        return (f if extra is None else f + extra(kp, mu)) / D

    if method == "adam":
        import optax  # only for the optax methods: the default BFGS does without its import

        sched = optax.exponential_decay(lr0, steps, lr1 / lr0)
        opt = optax.adam(sched)
        grad = jax.grad(objective)

        def step(carry, t):
            x, state = carry
            mu = mu0 * (mu1 / mu0) ** (t / jnp.maximum(steps - 1, 1))
            g = grad(x, mu)
            g = where(jnp.isfinite(g), g, 0.0)
            upd, state = opt.update(g, state, x)
            return (optax.apply_updates(x, upd), state), None

        (x, _), _ = jax.lax.scan(step, (x0, opt.init(x0)), jnp.arange(steps, dtype=x0.dtype))
    elif method == "bfgs":  # dense BFGS, fixed-shape line search: vmaps without while loops
        # All stages are one scan over the steps (mu and a stage-start flag per step), and
        # each step starts with the one value_and_grad it needs, at its own mu: the BFGS
        # update of the previous step's move is done there. So the objective is traced
        # once with its gradient and once for the trial steps (compile time).
        per = max(steps // stages, 1)
        n = x0.size
        eye = jnp.eye(n, dtype=x0.dtype)
        alphas = jnp.asarray(_ALPHAS, x0.dtype)
        vg = jax.value_and_grad(objective)

        def step(carry, inp):
            x, x_prev, g_prev, H, fresh, h, better_prev = carry
            mu, first = inp
            v, g = vg(x, mu)
            gf = where(jnp.isfinite(g), g, 0.0).ravel()
            # The previous step's BFGS update (x_prev -> x), within a stage only.
            s_, y_ = (x - x_prev).ravel(), gf - g_prev
            sy = jnp.vdot(s_, y_)
            good = (~first & better_prev
                    & (sy > 1e-12 * jnp.sqrt(jnp.vdot(s_, s_) * jnp.vdot(y_, y_))))
            rho = 1.0 / where(good, sy, 1.0)
            # First update of a stage: from the scaled identity (Nocedal & Wright, 6.20).
            Hs = where(fresh, sy / jnp.maximum(jnp.vdot(y_, y_), 1e-30) * eye, H)
            V = eye - rho * jnp.outer(s_, y_)
            H = where(good, V @ Hs @ V.T + rho * jnp.outer(s_, s_), H)
            # No trial step decreased J: restart from steepest descent, shorter steps.
            h = where(better_prev, h, h * _ALPHAS[-1] / 2)
            fresh = where(better_prev, fresh & ~good, True)
            # A new stage (penalty level): restart from steepest descent, first step h·D.
            H = where(first, eye, H)
            h = where(first, jnp.asarray(_H0, x.dtype), h)
            fresh = fresh | first
            sd = -h / jnp.maximum(jnp.linalg.norm(gf), 1e-30) * gf
            d = where(fresh, sd, -(H @ gf))
            bad = ~(jnp.vdot(gf, d) < 0.0) | ~jnp.all(jnp.isfinite(d))
            d = where(bad, sd, d)
            fresh = fresh | bad
            d = d.reshape(x.shape)
            # Every trial step at once (a fixed set), the lowest one wins.
            fs = jax.vmap(lambda a: objective(x + a * d, mu))(alphas)
            fs = where(jnp.isfinite(fs), fs, jnp.inf)
            k = jnp.argmin(fs)
            better = fs[k] < v
            x_new = where(better, x + alphas[k] * d, x)
            return (x_new, x, gf, H, fresh, h, better), None

        mus = mu0 * (mu1 / mu0) ** (jnp.arange(stages, dtype=x0.dtype) / max(stages - 1, 1))
        mu_t = jnp.repeat(mus, per)
        first = (jnp.arange(stages * per) % per) == 0
        # Every carry depends on x0, so under the caller's vmaps the scan's carries are
        # batched from the start: its batching rule then traces the body once per vmap
        # level instead of once more for each carry it finds batched (trace time).
        z = x0.ravel()[0] * 0.0
        init = (x0, x0, jnp.zeros(n, x0.dtype) + z, eye + z, z == 0.0,
                jnp.asarray(_H0, x0.dtype) + z, z != 0.0)
        (x, *_), _ = jax.lax.scan(step, init, (mu_t, first))
    else:  # L-BFGS with a zoom line search, restarted at each penalty level
        import optax

        opt = optax.lbfgs(memory_size=10)
        per = max(steps // stages, 1)

        def stage(x, mu):
            f = lambda y: objective(y, mu)
            vg = optax.value_and_grad_from_state(f)

            def step(carry, _):
                x, state = carry
                v, g = vg(x, state=state)
                upd, state = opt.update(g, state, x, value=v, grad=g, value_fn=f)
                x_new = optax.apply_updates(x, upd)
                x_new = where(jnp.all(jnp.isfinite(x_new)), x_new, x)
                return (x_new, state), None

            (x, _), _ = jax.lax.scan(step, (x, opt.init(x)), None, length=per)
            return x, None

        mus = mu0 * (mu1 / mu0) ** (jnp.arange(stages, dtype=x0.dtype) / max(stages - 1, 1))
        x, _ = jax.lax.scan(stage, x0, mus)
    return dom.start + x * D


def _checks(kp, dom, basis, terrain, threats, c_req, cos_lim_deg, max_agl):
    """The accept test of one candidate: every check with the contract's tolerances."""
    ctrl, traj, length, clear, vs = _measures(kp, dom, basis, terrain, threats, c_req, max_agl, 0.0)
    D = jnp.linalg.norm(dom.target - dom.start) + 1e-6
    # Violations are / D; the contract allows REL_TOL·max(1, |limit|) in scenario units.
    slack = REL_TOL * jnp.maximum(1.0, jnp.abs(threats.radar_radius)) / D
    ok_radar = jnp.all(vs[0] <= slack[:, None]) if vs[0].size else jnp.bool_(True)
    slack_z = REL_TOL * jnp.maximum(1.0, jnp.abs(threats.nofly_radius)) / D
    ok_nofly = jnp.all(vs[1] <= slack_z[:, None]) if vs[1].size else jnp.bool_(True)
    ok_low = jnp.all(clear >= c_req - REL_TOL * jnp.maximum(1.0, jnp.abs(c_req)))
    ok_agl = jnp.all(clear <= max_agl + REL_TOL * jnp.maximum(1.0, jnp.abs(max_agl)))
    ok_ceil = jnp.all(traj[:, 2] <= dom.ceiling + REL_TOL * jnp.maximum(1.0, jnp.abs(dom.ceiling)))
    cosines = turn_cosines(ctrl)
    turn = 180.0 - jnp.rad2deg(jnp.arccos(jnp.max(cosines)))
    ok_turn = turn <= cos_lim_deg + ANGLE_TOL_DEG
    ok = ok_radar & ok_nofly & ok_low & ok_agl & ok_ceil & ok_turn & jnp.all(jnp.isfinite(traj))
    worst = jnp.max(jnp.stack([jnp.max(v, initial=0.0) for v in vs]))
    return ok, length, ctrl, traj, worst


@filter_jit(options=POLISH_OPTIONS)  # the classic emitters: a cheaper compile (fdsjax._xla)
def polish(
    problem: PairsProblem,
    pairs: PairsSolution,
    *,
    steps: int = 90,
    max_agl=jnp.inf,
    ceiling=jnp.inf,
    mu=(1e2, 1e7),
    lr=(3e-3, 1e-6),
    margin: float = 2e-5,
    method: str = "bfgs",
    stages: int = 3,
    starts: int = 2,
    sides: int = 0,
    coarse: int = 0,
    refine: int = 30,
    keep: int = 2,
    ids=None,
    chunk: int = 0,
    agl_bound: bool = False,
) -> tuple[PairsSolution, PolishInfo]:
    """Polish every pair's best route (module docstring); pure JAX, jitted, vmapped over pairs.

    Args:
        problem: the pair problems the DE solved.
        pairs: the DE's solution (`solve_pairs`).
        steps: descent steps per pair and start (static; ``steps // stages`` per penalty
            level for BFGS and L-BFGS).
        max_agl: the top of the AGL band (height above ground a route may not exceed;
            ``inf`` for none).
        ceiling: an absolute altitude the route may not exceed (the airspace ceiling), on
            top of the problem's key-point cap ``problem.ceiling``.
        mu: (first, last) penalty weight of the continuation (pass an array to vary it
            without recompiling; Python floats are static under ``filter_jit``).
        lr: (first, last) Adam learning rate, in units of the pair's distance D (Adam only).
        margin: safety margin of the penalties, relative (radii, cosines) or in units of D.
        method: ``"bfgs"`` (module docstring; vmapped), ``"lbfgs"`` (optax L-BFGS with a
            zoom line search, restarted at each of `stages` penalty levels, ``steps //
            stages`` iterations each; pair after pair) or ``"adam"`` (Adam, learning rate
            decaying from ``lr[0]`` to ``lr[1]`` while the penalty grows continuously).
        stages: penalty levels of the BFGS / L-BFGS continuation (static).
        starts: descents per pair from the DE's key points and straight lines (static, 1 to
            8): the DE's, then the straight line A → T shifted across the track by 0,
            ±0.25 D, ±0.5 D, ±0.1 D (a descent keeps the side of each obstacle it starts
            on); the shortest candidate that passes the checks is the pair's.
        sides: also start from the 2**sides left/right combinations around the `sides`
            obstacles (radars, no-fly zones) nearest the line A → T (static; 0: none).
        coarse: samples of the descent's `stages` (static; 0: the report basis itself).
            With ``coarse > 0`` every start descends on the polyline through `coarse` of
            the report's samples (evenly spaced, both ends kept), then the `keep` starts
            lowest on that cost at the last penalty weight get `refine` more steps on the
            report's own samples, and only those are checked (module docstring).
        refine: steps of the final descent on the report's samples (static; with `coarse`).
        keep: starts carried from the coarse descent to the refine (static; with `coarse`).
        ids: the pairs to polish, ``[P]`` flat indices ``i * M + j`` (an array: its length is
            static, its values are not; repeats allowed); the others keep their route and
            are not accepted. Default: every pair searched (``problem.candidates``), or all.
        agl_bound: also penalise the AGL band's top between samples (static; a sound bound
            per segment from the terrain's range tables, `_agl_segments`; `plan` sets it where
            the scenario has a ``max_agl``): the route the gate judges exactly between samples
            (`fdsjax._plan._polish_gate`) is then the one the descent kept inside the band.
        chunk: polish the pairs `chunk` at a time (``lax.map`` over vmapped chunks; static,
            0: all in one vmap). Measured 1.6-1.7x fewer CPU seconds with 8 than with one
            vmap of 256-384 pairs (the working set of a chunk stays in cache). Not bit for bit
            the routes of one vmap: XLA fuses the chunks differently, and a descent the
            rounding sends elsewhere can end on another route (seen on swarm32's 384 pairs:
            up to 0.41 km on one pair; summed over 128 pairs, 2782.539 against 2782.535 km).

    Returns:
        (the pairs with each accepted route replaced, `PolishInfo`). A replaced pair gets
        the polished key points, control points, trajectory, length, time and report;
        its ``genes`` stay the DE's (the polish works on key points, outside the gene box).
    """
    n, m = problem.n_uavs, problem.n_targets
    doms = pair_domains(problem)
    flat = lambda x: x.reshape((n * m,) + x.shape[2:])
    fdoms = jax.tree_util.tree_map(flat, doms)
    top = jnp.minimum(fdoms.ceiling, jnp.asarray(ceiling, fdoms.ceiling.dtype))
    fdoms = eqx.tree_at(lambda d: d.ceiling, fdoms, top)
    kp0 = flat(pairs.key_points)
    basis = problem.report_basis
    terrain, threats, w = problem.terrain, problem.threats, problem.weights
    cos_lim = jnp.cos(jnp.pi - jnp.deg2rad(w.max_turn_deg))
    max_agl = jnp.asarray(max_agl, kp0.dtype)
    mu0, mu1 = jnp.asarray(mu[0], kp0.dtype), jnp.asarray(mu[1], kp0.dtype)
    lr0, lr1 = lr
    tb = problem.geom.bound if agl_bound else None

    # L-BFGS's zoom line search is a while loop: batched by vmap, every member runs as long
    # as the slowest and both branches of each step are evaluated (measured ~50x slower on
    # CPU), so starts and pairs run one after the other (lax.map); Adam is vmapped.
    def over(f, xs):
        return jax.lax.map(f, xs) if method == "lbfgs" else jax.vmap(f)(xs)

    def over_pairs(f, xs):
        lanes = jax.tree_util.tree_leaves(xs)[0].shape[0]
        if method != "lbfgs" and chunk and lanes > chunk:
            return jax.lax.map(f, xs, batch_size=chunk)
        return over(f, xs)

    unique = ids is None
    if ids is None and problem.candidates is not None:
        ids = (jnp.arange(n, dtype=problem.candidates.dtype)[:, None] * m
               + problem.candidates).reshape(-1)

    def one(k0, dom):
        # Starts: the DE's key points, then straight lines A -> T shifted across the track
        # (other sides of the obstacles: the descent keeps the side it starts on).
        D = jnp.linalg.norm(dom.target - dom.start)
        cross = jnp.cross(jnp.array([0.0, 0.0, 1.0], k0.dtype), dom.along)
        frac = jnp.arange(1, k0.shape[0] + 1, dtype=k0.dtype) / (k0.shape[0] + 1)
        line = dom.aux + frac[:, None] * (dom.target - dom.aux)
        offs = jnp.asarray(_OFFSETS[: max(starts - 1, 0)], k0.dtype)
        cands = jnp.concatenate([k0[None], line[None] + offs[:, None, None] * D * cross,
                                 _side_starts(k0, dom, threats, sides)], axis=0)

        # The clearance floor is the DE route's (never worse than it where it is low).
        c_req = _c_req(k0, dom, basis, terrain, threats)
        descend = lambda b, cr, n_steps, m0, n_stages: lambda c: _polish_one(
            c, dom, b, terrain, threats, cos_lim, max_agl, n_steps, m0, mu1, lr0, lr1, margin,
            method, n_stages, cr, bound=tb)
        if coarse:
            # Coarse to fine: every start on `coarse` samples, the `keep` lowest refined.
            rows = _coarse_rows(basis.shape[0], coarse)
            kps = over(descend(basis[rows], c_req[rows], steps, mu0, stages), cands)
            cost = jax.vmap(lambda k: _objective(k, dom, basis[rows], terrain, threats,
                                                 c_req[rows], cos_lim, max_agl, margin, mu1,
                                                 tb))(kps)
            top = jnp.argsort(where(jnp.isfinite(cost), cost, jnp.inf))[:min(keep, len(cands))]
            kps = over(descend(basis, c_req, refine, mu1, 1), kps[top])
        else:
            kps = over(descend(basis, c_req, steps, mu0, stages), cands)
        # One check of every candidate and of the DE's own route (the last row).
        oks, lengths, ctrls, trajs, worsts = jax.vmap(
            lambda k: _checks(k, dom, basis, terrain, threats, c_req, w.max_turn_deg, max_agl)
        )(jnp.concatenate([kps, k0[None]], axis=0))
        ok0, length0 = oks[-1], lengths[-1]
        oks, lengths = oks[:-1], lengths[:-1]
        b = jnp.argmin(where(oks, lengths, jnp.inf))
        kp, ctrl, traj, length, ok, worst = kps[b], ctrls[b], trajs[b], lengths[b], oks[b], worsts[b]
        accept = ok & ((length < length0) | ~ok0)
        return kp, ctrl, traj, length, length0, ok, accept, worst

    if ids is None:
        kp, ctrl, traj, length, length0, ok, accept, worst = over_pairs(lambda a: one(*a), (kp0, fdoms))
    else:  # only the pairs searched (planner.pair_candidates) or asked for (ids); the others
        # keep their route (a placeholder where not searched)
        ids = jnp.asarray(ids).reshape(-1)
        got = over_pairs(lambda a: one(*a),
                         (kp0[ids], jax.tree_util.tree_map(lambda x: x[ids], fdoms)))
        keep = (kp0, flat(pairs.control_points), flat(pairs.trajectory), flat(pairs.length),
                flat(pairs.length))
        base = keep + tuple(jnp.zeros((n * m,) + x.shape[1:], x.dtype) for x in got[len(keep):])
        kp, ctrl, traj, length, length0, ok, accept, worst = (
            b.at[ids].set(x.astype(b.dtype), unique_indices=unique) for b, x in zip(base, got))
    un = lambda x: x.reshape((n, m) + x.shape[1:])
    kp, ctrl, traj, length, length0, ok, accept, worst = jax.tree_util.tree_map(
        un, (kp, ctrl, traj, length, length0, ok, accept, worst)
    )

    # The polished routes' reports, as solve_pairs reports the DE's (same basis, threats).
    geom = eqx.tree_at(lambda g: g.margin, problem.geom, jnp.zeros_like(problem.geom.margin))

    def report(k, dom):
        f, tr, t = path_terms(dom, k, basis, terrain, threats, w, geom)
        return f, t["range_cost"], t["threat"], jnp.min(t["clearance"]), t["cosines"]

    f, rc, thr, mclear, cosines = jax.vmap(report)(flat(kp), fdoms)
    f, rc, thr, mclear, cosines = (un(x) for x in (f, rc, thr, mclear, cosines))
    turn = 180.0 - jnp.rad2deg(jnp.arccos(jnp.max(cosines, axis=-1)))
    r0 = pairs.report

    def pick(new, old):
        a = accept.reshape(accept.shape + (1,) * (old.ndim - 2))
        return where(a, new.astype(old.dtype), old)

    rep = eqx.tree_at(
        lambda r: (r.length, r.fitness, r.range_cost, r.threat, r.min_clearance,
                   r.radar_intrusion, r.nofly_intrusion, r.max_turn_deg, r.above_ceiling,
                   r.feasible),
        r0,
        (
            pick(length, r0.length),
            pick(where(jnp.isnan(f), jnp.inf, f), r0.fitness),
            pick(rc, r0.range_cost),
            pick(thr, r0.threat),
            pick(mclear, r0.min_clearance),
            pick(jnp.zeros_like(accept), r0.radar_intrusion),
            pick(jnp.zeros_like(accept), r0.nofly_intrusion),
            pick(turn, r0.max_turn_deg),
            pick(jnp.zeros_like(accept), r0.above_ceiling),
            pick(jnp.ones_like(accept), r0.feasible),
        ),
    )
    new = eqx.tree_at(
        lambda s: (s.key_points, s.control_points, s.trajectory, s.length, s.time_h,
                   s.fitness, s.feasible, s.report),
        pairs,
        (
            pick(kp, pairs.key_points),
            pick(ctrl, pairs.control_points),
            pick(traj, pairs.trajectory),
            pick(length, pairs.length),
            pick(length / problem.vmax[:, None], pairs.time_h),
            rep.fitness,
            rep.feasible,
            rep,
        ),
    )
    if ids is None:
        polished = jnp.ones((n, m), bool)
    else:
        polished = jnp.zeros(n * m, bool).at[ids].set(True).reshape(n, m)
    info = PolishInfo(accepted=accept, length_before=length0, length_after=length,
                      checks_ok=ok, violation=worst, polished=polished)
    return new, info


def polish_cost(
    problem: PairsProblem,
    key_points: Float[Array, "N M K 3"],
    *,
    mu=1e7,
    margin: float = 2e-5,
    max_agl=jnp.inf,
    ceiling=jnp.inf,
    agl_bound: bool = False,
) -> Float[Array, "N M"]:
    """The smooth cost `polish` descends, of every pair's key points, in length units.

    ``D · J = L + D · mu · P`` (module docstring): the flown length plus the penalties at
    weight `mu` (the last weight of `polish`'s continuation by default) with the same margin,
    the required clearance being ``min_clearance``; ``agl_bound`` (static) as `polish`'s.
    Pure and differentiable in every leaf of `problem` (threat positions and radii included)
    and in `key_points`: at a route `polish` converged on, its gradient in a threat's leaves is the sensitivity of the polished
    length to that threat (envelope theorem; ``experiments/sensitivity.py``).
    """
    doms = pair_domains(problem)
    top = jnp.minimum(doms.ceiling, jnp.asarray(ceiling, doms.ceiling.dtype))
    doms = eqx.tree_at(lambda d: d.ceiling, doms, top)
    basis = problem.report_basis
    cos_lim = jnp.cos(jnp.pi - jnp.deg2rad(problem.weights.max_turn_deg))

    def one(kp, dom):
        return _objective(kp, dom, basis, problem.terrain, problem.threats, dom.min_clearance,
                          cos_lim, jnp.asarray(max_agl, kp.dtype), margin, mu,
                          problem.geom.bound if agl_bound else None)

    return jax.vmap(jax.vmap(one))(key_points, doms)
