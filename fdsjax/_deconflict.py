"""De-confliction by timing: speeds and waits chosen so that routes that cross in space pass
at different times (the plan's separation conflicts the assignment could not remove).

The assignment scores every permutation under the fixed timing rule of
:func:`fdsjax._assign.schedule` (fly at ``V_max``, leave as early as allowed, delay only for
the order constraints), so two UAVs whose routes cross at the same instant conflict (C8)
whatever else the assignment does with them. After the assignment, where the plan's check
still finds separation conflicts, :func:`deconflict` changes the timing of one UAV at a
time:

- a slower speed inside ``[vmin, vmax]`` (finer steps near ``vmax``: the smallest slow-down
  that clears the conflict costs least), or a wait inside ``[wmin, wmax]`` where the
  scenario's wait window allows one; the route is never changed;
- each candidate is scored by the plan's check itself (:func:`fdsjax._assign._evaluate` on
  the check's problem, with the candidate timing): Eq. (11)'s total, so every constraint
  counts as the check counts it (flight time ``T_time``, order, range, separation with every
  other UAV) and a slower UAV that becomes the longest flight pays Eq. (11)'s time term;
- per round, the best single-UAV change over both UAVs of every conflicting pair is kept
  when it lowers the total; where none does (every slow-down that clears one conflict makes
  another: a dense swarm), the best joint change of two UAVs (:func:`_joint`): for the
  :data:`JOINT_PAIRS` least deep conflicts ``(i, j)``, each UAV's candidates crossed with the
  other's, and where one UAV's candidate leaves it in conflict with one other UAV ``m``
  only, that candidate crossed with ``m``'s (scored by :func:`_score2`, both UAVs' changes
  in the check's evaluation); where neither lowers it, a plateau move (at most
  :data:`PLATEAU`): one UAV's change with as many violations that moves the conflicts on to
  a set not seen yet (the shallowest new conflicts first), for the next rounds to clear;
  rounds repeat until no conflict is left, no change lowers the total, or :data:`ROUNDS`
  rounds, and the lowest total reached is the result. The greedy's rounds are as without the joint changes up
  to the first round none lowers the total: the result is never worse.

The result is a timing for :func:`fdsjax._assign.evaluate_assignment` (``speed``, ``wait``);
the check and the verifier judge it as they judge any timing.

Eq. (11) counts a separation conflict as any other violation, so the assignment may prefer
an assignment with a violation no timing changes (a payload, say) to one whose only conflict
a timing clears: where the chosen assignment keeps violations, `plan()` also checks the
other methods' assignments (the LSA seed, the DE, ...) and, for N! <= 720, up to 5 of the
enumeration's next best, with their conflicts re-timed here (`fdsjax._plan._retime_candidates`),
and keeps the one with the fewest violations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._assign import (AssignProblem, AssignResult, _base, _cpa, _given_timing, _lattice_ends,
                      _positions, _row_distances, _separation, _total, _uav_points)
from ._xla import host_put, where

__all__ = ["ROUNDS", "deconflict", "deconflict_check"]

#: Rounds of single-UAV timing changes (each removes at least one unit of Eq. 11's total).
ROUNDS = 16
#: Speeds tried per UAV: ``vmax * (1 - x)``, ``x`` on a quadratic grid up to ``1 - vmin/vmax``.
N_SPEEDS = 40
#: Waits tried per UAV (where ``wmax > wmin``): evenly over ``[wmin, wmax]``.
N_WAITS = 24
#: Candidate timings scored per compiled call (a fixed shape: one compile).
CHUNK = 32
#: Joint timings of two UAVs scored per compiled call (a fixed shape: one compile).
JOINT_CHUNK = 128
#: Conflicts whose two UAVs a joint round tries (the least deep first): bounds a round's cost
#: (at most ``JOINT_PAIRS * 2 * 2 * N_SPEEDS**2`` candidates without wait windows).
JOINT_PAIRS = 4
#: Joint candidates one de-confliction may score in all (then single changes only): bounds
#: the cost where conflicts stay (about 160 compiled calls of JOINT_CHUNK).
JOINT_BUDGET = 20_000
#: Plateau moves (the conflict moved on, as many violations) allowed where neither a single
#: nor a joint change lowers the total; the lowest total reached is kept.
PLATEAU = 4


#: Candidates are scored against ``min_sep * (1 + SEP_MARGIN)``: a timing that clears the
#: check's instants by a hair could fall short on the verifier's exact closest approach.
SEP_MARGIN = 0.01


def _margin(problem: AssignProblem) -> AssignProblem:
    # On the host (the float32 product XLA's eager multiply gives; no program compiled).
    ms = np.asarray(problem.min_sep)
    return eqx.tree_at(lambda q: q.min_sep, problem,
                       host_put(ms * np.asarray(1 + SEP_MARGIN, ms.dtype)))


@eqx.filter_jit
def _distances(problem: AssignProblem, perm, speed, wait):
    """``[N, N]`` separation distances under the timing ``speed``, ``wait`` ([N]): the check's
    own (:func:`fdsjax._assign._separation`, its instants and formulas)."""
    return _separation(problem, perm, _given_timing(problem, perm, speed, wait), False)[1]


def _candidate_timings(p: AssignProblem, perm, speed0, wait0, speed, wait):
    """What `_score` and `_score2` share (traced inside them): the current timing's schedule
    and lattice instants, each candidate's schedule and per-UAV base, and whether it keeps
    the current lattice (``ok``)."""
    sched0 = _given_timing(p, perm, speed0, wait0)
    lo0, hi0 = _lattice_ends(p, sched0)
    times = jnp.linspace(lo0, hi0, p.n_time)
    scheds = jax.vmap(lambda s, w: _given_timing(p, perm, s, w))(speed, wait)
    bases = jax.vmap(lambda sc: _base(p, perm, sc))(scheds)
    ends = jax.vmap(lambda sc: jnp.stack(_lattice_ends(p, sc)))(scheds)
    ok = (ends[:, 0] == lo0) & (ends[:, 1] == hi0)
    return sched0, times, scheds, bases, ok


@eqx.filter_jit
def _score(problem: AssignProblem, perm, speed0, wait0, others, speed, wait, k):
    """Eq. (11) totals ``[B]``, violation counts ``[B]``, lattice flags ``[B]`` and UAV
    ``k[b]``'s separation rows ``[B, N]`` of the
    timings ``speed``, ``wait`` ([B, N]), candidate ``b`` changing UAV ``k[b]`` only from the
    current timing ``speed0``, ``wait0`` ([N]).

    UAV ``k[b]``'s separation row is computed with the check's instants and formulas
    (:func:`fdsjax._assign._cpa` on the lattice, the interval both are airborne, its exact
    ends), every candidate on the pair axis (``[B, N]`` pairs, one scan); every other UAV
    pair's conflicts are counted as under the current timing (``others[k]``: the conflicts
    without UAV ``k``). ``ok``: the candidate keeps the current lattice (else its row is
    meaningless)."""
    p = problem
    n, b = p.n, k.shape[0]
    sched0, times, scheds, bases, ok = _candidate_timings(p, perm, speed0, wait0, speed, wait)
    rows = jnp.arange(b)
    wk, ak = scheds.wait[rows, k], scheds.arrival[rows, k]  # [B]
    lo = jnp.maximum(wk[:, None], sched0.wait[None, :])  # [B, N]
    hi = jnp.minimum(ak[:, None], sched0.arrival[None, :])
    # Candidate b's UAV on the lattice and at its pairs' interval ends; the others there.
    nt = times.shape[0]
    q = jnp.concatenate([jnp.broadcast_to(times, (b, nt)), lo, hi], axis=1)
    mine = jax.vmap(lambda sc, kk, t: _uav_points(p, perm, sc, kk[None], t[None])[0])(
        scheds, k, q)  # [B, T + 2N, 3]
    theirs = _uav_points(p, perm, sched0, jnp.arange(n), jnp.concatenate([lo.T, hi.T], axis=1))
    lat = mine[:, :nt]  # the check's problem: no sep_bound channel (`deconflict` asks)
    pos = jnp.concatenate([_positions(p, perm, sched0, times, jnp.arange(n)),
                           jnp.transpose(lat, (1, 2, 0))], axis=2)  # [T, C, N + B]
    r_lo = jnp.moveaxis(mine[:, nt:nt + n] - jnp.swapaxes(theirs[:, :b], 0, 1), -1, 0)
    r_hi = jnp.moveaxis(mine[:, nt + n:] - jnp.swapaxes(theirs[:, b:], 0, 1), -1, 0)
    ia = jnp.broadcast_to((n + rows)[:, None], (b, n))
    ib = jnp.broadcast_to(jnp.arange(n)[None, :], (b, n))
    sq, _ = _cpa(times, pos, ia, ib, r_lo, r_hi, lo, hi, False)
    d = _row_distances(p, perm, sq, lo, hi, k)  # as the check's rows
    count = bases.count + others[k] + jnp.sum(d < p.min_sep, axis=1, dtype=jnp.int32)
    total = jax.vmap(lambda bs, sc, c: _total(p, bs, sc, c))(bases, scheds, count)
    return total, count, ok, d


@eqx.filter_jit
def _score2(problem: AssignProblem, perm, speed0, wait0, others, speed, wait, k, k2):
    """:func:`_score` for candidates that change two UAVs: ``k[b]`` and ``k2[b]`` (the
    timings ``speed``, ``wait`` [B, N] hold both changes; every other UAV as in ``speed0``,
    ``wait0``). UAV ``k[b]``'s row is computed against the candidate's timing (``k2[b]``'s
    lattice positions and interval ends under its change); ``others`` ([B]): the conflicts
    without UAV ``k[b]`` under the candidate's timing (``k2[b]``'s row included)."""
    p = problem
    n, b = p.n, k.shape[0]
    sched0, times, scheds, bases, ok = _candidate_timings(p, perm, speed0, wait0, speed, wait)
    rows = jnp.arange(b)
    wk, ak = scheds.wait[rows, k], scheds.arrival[rows, k]  # [B]
    lo = jnp.maximum(wk[:, None], scheds.wait)  # [B, N]: the candidate's own timing
    hi = jnp.minimum(ak[:, None], scheds.arrival)
    nt = times.shape[0]
    q = jnp.concatenate([jnp.broadcast_to(times, (b, nt)), lo, hi], axis=1)
    mine = jax.vmap(lambda sc, kk, t: _uav_points(p, perm, sc, kk[None], t[None])[0])(
        scheds, k, q)  # [B, T + 2N, 3]
    second = jax.vmap(lambda sc, kk: _uav_points(p, perm, sc, kk[None], times[None])[0])(
        scheds, k2)  # [B, T, 3]: UAV k2 on the lattice under its change
    theirs = jax.vmap(lambda sc, a, z: _uav_points(p, perm, sc, jnp.arange(n),
                                                   jnp.stack([a, z], axis=1)))(
        scheds, lo, hi)  # [B, N, 2, 3]
    pos = jnp.concatenate([_positions(p, perm, sched0, times, jnp.arange(n)),
                           jnp.transpose(mine[:, :nt], (1, 2, 0)),
                           jnp.transpose(second, (1, 2, 0))], axis=2)  # [T, C, N + 2B]
    r_lo = jnp.moveaxis(mine[:, nt:nt + n] - theirs[:, :, 0], -1, 0)
    r_hi = jnp.moveaxis(mine[:, nt + n:] - theirs[:, :, 1], -1, 0)
    ia = jnp.broadcast_to((n + rows)[:, None], (b, n))
    ib = jnp.arange(n)[None, :]
    ib = where(ib == k2[:, None], (n + b + rows)[:, None], ib)
    sq, _ = _cpa(times, pos, ia, ib, r_lo, r_hi, lo, hi, False)
    d = _row_distances(p, perm, sq, lo, hi, k)
    count = bases.count + others + jnp.sum(d < p.min_sep, axis=1, dtype=jnp.int32)
    total = jax.vmap(lambda bs, sc, c: _total(p, bs, sc, c))(bases, scheds, count)
    return total, count, ok


def _candidates(problem: AssignProblem, k: int, speed, wait):
    """UAV ``k``'s candidate timings (every other UAV as it is): ``[C, N]`` speeds, waits."""
    vmin, vmax, wmin, wmax = (float(np.asarray(x)[k]) for x in (
        problem.vmin, problem.vmax, problem.wmin, problem.wmax))  # host reads: no program
    x = (1 - vmin / vmax) * np.linspace(0, 1, N_SPEEDS) ** 2
    speeds = np.unique(np.clip(vmax * (1 - x), vmin, vmax))
    rows_s = np.repeat(speed[None], speeds.size, 0)
    rows_s[:, k] = speeds
    rows_w = np.repeat(wait[None], speeds.size, 0)
    if wmax > wmin:
        waits = np.linspace(wmin, wmax, N_WAITS)
        ws = np.repeat(wait[None], waits.size, 0)
        ws[:, k] = waits
        rows_s = np.concatenate([rows_s, np.repeat(speed[None], waits.size, 0)])
        rows_w = np.concatenate([rows_w, ws])
    return rows_s, rows_w


def _chunked(fn, chunk, batched, dtypes):
    """``fn`` on the arrays ``batched`` (a common first axis), ``chunk`` rows at a time (the
    last padded: one compiled shape), its outputs concatenated (numpy)."""
    c = batched[0].shape[0]
    pad = -c % chunk
    batched = [np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in batched]
    out = []
    for i in range(0, c + pad, chunk):
        out.append([np.asarray(x) for x in fn(*(host_put(a[i:i + chunk], t)
                                                 for a, t in zip(batched, dtypes)))])
    return [np.concatenate(x)[:c] for x in zip(*out)]


def _scores(problem: AssignProblem, perm, speed0, wait0, others, speeds, waits, owner):
    """Totals, counts, lattice flags and rows of ``[C, N]`` timings, :data:`CHUNK` at a
    time (the last padded)."""
    dt = problem.length.dtype
    s0, w0 = host_put(speed0, dt), host_put(wait0, dt)
    return _chunked(lambda s, w, k: _score(problem, perm, s0, w0, others, s, w, k), CHUNK,
                    [speeds, waits, owner], [dt, dt, jnp.int32])


def _joint(problem: AssignProblem, pm: AssignProblem, perm, speed, wait, conf, dist,
           total, budget):
    """Two-UAV changes for the conflicts ``conf`` (``[N, N]`` upper triangle, with the
    margin; ``dist``: the distances, the :data:`JOINT_PAIRS` least deep conflicts tried): for
    each UAV ``f`` of a conflicting pair ``(f, o)`` and each of ``f``'s candidate timings,
    every candidate timing of ``o`` and, where ``f``'s change leaves ``f`` in conflict with
    one other UAV ``m`` only, of ``m`` (the conflict moved on, then cleared), each scored by
    the check's evaluation with both changes; the conflicts one at a time, up to the first
    with a change whose total is below ``total`` or one whose candidates would pass
    ``budget[0]`` (the candidates left to this de-confliction, decremented). Returns ``(speeds, waits, totals, pairs)``
    of the last conflict tried (``[C, N]``, ``[C, N]``, ``[C]`` with +inf where the lattice
    moves, ``[C, 2]``) or None."""
    dt = problem.length.dtype
    sym = conf | conf.T
    n_conf = int(conf.sum())
    others = n_conf - sym.sum(axis=1)
    msm = float(pm.min_sep)
    s0, w0 = host_put(speed, dt), host_put(wait, dt)
    ii, jj = np.nonzero(conf)
    order = np.argsort(-dist[ii, jj], kind="stable")[:JOINT_PAIRS]
    got = None
    for i, j in zip(ii[order], jj[order]):
        oth, cand_s, cand_w, kk, kk2 = [], [], [], [], []
        for f, o in ((int(i), int(j)), (int(j), int(i))):
            sf, wf = _candidates(problem, f, speed, wait)
            _, _, ok_f, d_f = _scores(pm, perm, speed, wait, host_put(others, jnp.int32),
                                      sf, wf, np.full(sf.shape[0], f))
            near = d_f < msm  # f's row under each of its candidates
            for a in np.nonzero(ok_f)[0]:
                partners = set(np.nonzero(near[a])[0].tolist()) - {o}
                ms = [o] + (sorted(partners) if len(partners) == 1 else [])
                for m in ms:
                    # Conflicts without m under f's change: those without f or m now, and
                    # f's new row with every UAV but m.
                    rest = n_conf - sym[f].sum() - sym[m].sum() + sym[f, m]
                    sm, wm = _candidates(problem, m, speed, wait)
                    s_new = np.repeat(sf[a][None], sm.shape[0], 0)
                    w_new = np.repeat(wf[a][None], sm.shape[0], 0)
                    s_new[:, m], w_new[:, m] = sm[:, m], wm[:, m]
                    cand_s.append(s_new)
                    cand_w.append(w_new)
                    oth.append(np.full(sm.shape[0], rest + near[a].sum() - near[a, m]))
                    kk.append(np.full(sm.shape[0], m))
                    kk2.append(np.full(sm.shape[0], f))
        if not cand_s:
            continue
        s_all, w_all = np.concatenate(cand_s), np.concatenate(cand_w)
        if s_all.shape[0] > budget[0]:
            break
        budget[0] -= s_all.shape[0]
        k, k2 = np.concatenate(kk), np.concatenate(kk2)
        tot, _, ok = _chunked(
            lambda o, s, w, a, b: _score2(pm, perm, s0, w0, o, s, w, a, b), JOINT_CHUNK,
            [np.concatenate(oth), s_all, w_all, k, k2],
            [jnp.int32, dt, dt, jnp.int32, jnp.int32])
        got = s_all, w_all, np.where(ok, tot, np.inf), np.stack([k2, k], axis=1)
        if got[2].min() < total:  # the first conflict with a change that lowers the total
            break
    return got


def deconflict(problem: AssignProblem, result: AssignResult, *, rounds: int = ROUNDS,
               joint: bool = True, plateau: int = PLATEAU, progress=None) -> dict | None:
    """A timing with fewer separation conflicts than ``result``'s, or None.

    Args:
        problem: the plan's check problem (the instants the check judges separation on;
            ``sep_bound`` off, else ValueError).
        result: the checked assignment (``evaluate_assignment(problem, perm)``).
        rounds: at most this many changes (of one UAV, or of two together).
        joint: where no single-UAV change lowers the total, try changing two UAVs together
            (:func:`_joint`), then plateau moves (False: the single changes only).
        plateau: at most this many plateau moves.
        progress: optional callable taking a progress line.

    Returns:
        None when ``result`` has no separation conflict or no timing change lowers its Eq. (11)
        total (separation against ``min_sep * (1 + SEP_MARGIN)``); else ``{"speed", "wait"}``
        ([N] numpy, float64), ``"changed"`` (the UAVs whose timing changed), ``"total"`` (of
        the new timing, with that margin), ``"conflicts_before"`` and
        ``"conflicts_after"`` (UAV pairs closer than ``min_sep`` on the check's instants).
    """
    if problem.sep_bound:  # the search's bound between instants: never the check's problem
        raise ValueError("deconflict scores on the check's problem (sep_bound=False)")
    perm = result.perm
    if not np.asarray(result.violations.pair_violated).any():
        return None
    dt = problem.length.dtype
    pm = _margin(problem)
    speed = np.asarray(result.speed, np.float64).copy()
    wait = np.asarray(result.wait, np.float64).copy()
    sp0, wt0 = speed.copy(), wait.copy()
    d_len = np.asarray(problem.length, np.float64)[np.arange(problem.n), np.asarray(perm)]

    dist = np.asarray(_distances(pm, perm, host_put(speed, dt), host_put(wait, dt)))
    ms, msm = float(problem.min_sep), float(pm.min_sep)
    before = int(np.triu(dist < ms, 1).sum())
    # The current total with the margin: UAV 0's row recomputed, the others counted.
    conf = np.triu(dist < msm, 1)
    others0 = int(conf.sum()) - (conf | conf.T).sum(axis=1)
    tot0 = _scores(pm, perm, speed, wait, host_put(others0, jnp.int32), speed[None],
                   wait[None], np.zeros(1, int))
    total = float(tot0[0][0])
    changed = set()
    kept = (total, speed, wait, set())  # the lowest total reached (plateau moves may not)
    seen, plateaus, budget = set(), 0, [JOINT_BUDGET]
    for _ in range(rounds):
        conf = np.triu(dist < msm, 1)
        if not conf.any():
            break
        seen.add(conf.tobytes())
        sym = conf | conf.T
        others = int(conf.sum()) - sym.sum(axis=1)
        uavs = np.unique(np.nonzero(conf)[0].tolist() + np.nonzero(conf)[1].tolist())
        cands = [_candidates(problem, int(k), speed, wait) for k in uavs]
        owner = np.concatenate([np.full(c[0].shape[0], k) for k, c in zip(uavs, cands)])
        s_all = np.concatenate([c[0] for c in cands])
        w_all = np.concatenate([c[1] for c in cands])
        tot, _, ok, rows = _scores(pm, perm, speed, wait, host_put(others, jnp.int32),
                                   s_all, w_all, owner)
        tot = np.where(ok, tot, np.inf)
        got = None
        if not tot.min() < total and joint:
            got = _joint(problem, pm, perm, speed, wait, conf, dist, total, budget)
        if tot.min() < total:
            # Of the lowest totals, the smallest shift of the UAV's arrival.
            shift = np.abs(d_len[owner] / s_all[np.arange(owner.size), owner]
                           + w_all[np.arange(owner.size), owner]
                           - d_len[owner] / sp0[owner] - wt0[owner])
            best = int(np.lexsort((shift, tot))[0])
            moved = [int(owner[best])]
        elif got is not None and got[2].min() < total:
            # No single change lowers the total: two UAVs at once.
            s_all, w_all, tot, pair = got
            shift = np.abs(d_len[pair] / np.take_along_axis(s_all, pair, 1)
                           + np.take_along_axis(w_all, pair, 1)
                           - d_len[pair] / sp0[pair] - wt0[pair]).sum(axis=1)
            best = int(np.lexsort((shift, tot))[0])
            moved = [int(x) for x in pair[best]]
        else:
            # Neither: a plateau move (one UAV's change with as many violations that moves
            # the conflicts on to a set not seen yet; the shallowest new conflicts first).
            if not joint or plateaus >= plateau or budget[0] <= 0:
                break
            depth = np.full(owner.size, np.inf)
            keys = {}
            idx = np.arange(problem.n)
            for c in np.nonzero(tot < total + 0.5 * float(problem.violation))[0]:
                k = int(owner[c])
                new = conf.copy()
                new[k, :] = new[:, k] = False
                near = rows[c] < msm
                new[np.minimum(k, idx)[near], np.maximum(k, idx)[near]] = True
                if new.tobytes() not in seen:
                    depth[c] = np.max(msm - rows[c][near], initial=0.0)
                    keys[c] = new.tobytes()
            if not np.isfinite(depth).any():
                break
            best = int(np.argmin(depth))
            seen.add(keys[best])
            plateaus += 1
            moved = [int(owner[best])]
        speed, wait = s_all[best].copy(), w_all[best].copy()
        total = float(tot[best])
        changed.update(moved)
        if total < kept[0]:
            kept = (total, speed.copy(), wait.copy(), set(changed))
        dist = np.asarray(_distances(pm, perm, host_put(speed, dt), host_put(wait, dt)))
        if progress is not None:
            what = " and ".join(
                f"UAV {k} at {speed[k]:.6g} (of [{float(np.asarray(problem.vmin)[k]):.6g}, "
                f"{float(np.asarray(problem.vmax)[k]):.6g}]), wait {wait[k]:.6g} h"
                for k in moved)
            progress(f"      de-confliction: {what}: {int(np.triu(dist < ms, 1).sum())} "
                     f"separation conflict(s) left, total {total:.6g}")
    total, speed, wait, changed = kept
    if not changed:
        return None
    dist = np.asarray(_distances(pm, perm, host_put(speed, dt), host_put(wait, dt)))
    return {"speed": speed, "wait": wait, "changed": sorted(changed), "total": total,
            "conflicts_before": before, "conflicts_after": int(np.triu(dist < ms, 1).sum())}


def deconflict_check(problem: AssignProblem, out, timed_check, took=None, progress=None):
    """`fdsjax.plan`'s step after the check: ``out`` (the check's outputs, its
    `AssignResult` first) again under a timing of :func:`deconflict` where that has a lower
    Eq. (11) total by the check's own rules, else ``out`` as it is.

    ``timed_check(speed, wait)`` runs the plan's check under that timing; ``took(name,
    compile_s, run_s)`` records the step's time (compiles included in the run)."""
    import time

    result = out[0]
    if not bool(np.asarray(result.violations.pair_violated).any()):
        return out
    t0 = time.perf_counter()
    if progress is not None:
        n = int(np.triu(np.asarray(result.violations.pair_violated), 1).sum())
        progress(f"      {n} separation conflict(s): de-confliction by speeds and waits, "
                 f"one UAV at a time (two where one cannot), scored by the check")
    got = deconflict(problem, result, progress=progress)
    new = None
    if got is not None:
        dt = problem.length.dtype
        new = timed_check(host_put(got["speed"], dt), host_put(got["wait"], dt))
    if took is not None:
        took("deconflict", 0.0, time.perf_counter() - t0)
    if new is None or not float(new[0].total) < float(result.total):
        if progress is not None:
            progress("      de-confliction: no timing lowers the total; the timing rule's "
                     "stands")
        return out
    if progress is not None:
        progress(f"      de-confliction: UAVs {', '.join(map(str, got['changed']))} re-timed; "
                 f"separation conflicts {got['conflicts_before']} -> {got['conflicts_after']},"
                 f" total {float(result.total):.6g} -> {float(new[0].total):.6g} "
                 f"({time.perf_counter() - t0:.1f} s)")
    return new
