"""Sensitivity of a polished route's length to a radar's position and radius, by jax.grad.

    python experiments/sensitivity.py [--quick] [--out results/sensitivity]

One UAV flies 90 km past a radar it must go around (flat ground, key points capped below the
radar's top, so the route passes beside it). `fdsjax.solve_pairs` then `fdsjax.polish` give
the shortest flyable route (the polish runs in float64 here). At that route the radar is the
active constraint g = R - (closest approach of the flown polyline to the centre) = 0, so the
sensitivity of the polished length L* to the radar's parameters theta = (x, y, z, R) is
sum_s lam_s dg_s/dtheta over the segments s that touch the radar (within ACTIVE_KM), lam_s
their KKT multipliers (grad L = -sum_s lam_s grad g_s in the key points, non-negative
least squares). Every piece
is a ``jax.grad`` of pure functions with the radar's centre and radius as pytree leaves of the
`PairsProblem` (L: `fdsjax.polish_cost` with mu = 0, the flown length). Two checks, written to
results.md:

* against central finite differences of sum_s lam_s g_s at the same key points (float64, step
  1e-6 km): the derivative itself;
* the gradient against central finite differences of the re-polished length (the radar moved
  by +-h, the route polished again from the same DE route, all 8 in one vmapped call): the
  sensitivity of the optimum.

Figure: the route around the radar with the gradient of the length in the radar's centre drawn
as an arrow, and the re-polished length against the radius with the gradient's tangent line.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from scipy.optimize import nnls

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import fdsjax  # noqa: E402

ACTIVE_KM = 5e-3  # segments this close to the radar's boundary (beside the closest) are active
RADAR = ([50.0, 33.0, 0.0], 12.0)  # centre (km), radius (km): 3 km off the straight line


def scenario(population: int, generations: int) -> fdsjax.Scenario:
    return fdsjax.Scenario.from_dict({
        "name": "sensitivity", "unit": "km",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 100, 0, 60]},
        "uav": [{"start": [5, 30, 1], "max_range": 500, "speed": [20, 30], "max_time": 10,
                 "payload": 1}],
        "target": [{"position": [95, 30, 1]}],
        "radar": [{"center": RADAR[0], "radius": RADAR[1]}],
        "planner": {"population": population, "generations": generations, "key_points": 6,
                    "groups": 5, "pa": [10, 20, 1], "aux_offset": [1, 0, 0], "ceiling": 3},
    })


def _segment_distance(c, traj):
    """Distance from point c to every segment of the polyline traj [S, 3]."""
    a, d = traj[:-1], traj[1:] - traj[:-1]
    t = jnp.clip(jnp.sum((c - a) * d, axis=-1) / jnp.sum(d * d, axis=-1), 0.0, 1.0)
    return jnp.linalg.norm(a + t[:, None] * d - c, axis=-1)


def _f64(tree):
    return jax.tree_util.tree_map(
        lambda x: x.astype(jnp.float64) if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating)
        else x, tree)


def _with_radar(prob, centre, radius):
    return eqx.tree_at(lambda p: (p.threats.radar_center, p.threats.radar_radius), prob,
                       (centre[None], radius[None]))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out or C.ROOT / "results" / ("sensitivity-quick" if args.quick else "sensitivity"))
    pop, gens, steps = (15, 40, 60) if args.quick else (30, 150, 300)
    h_move = 0.25  # km, the step of the re-polish differences
    m = C.machine()
    s = scenario(pop, gens)
    prob32 = fdsjax.PairsProblem.from_scenario(s)
    solver = fdsjax.ADEA(population=pop, groups=5)
    t0 = time.perf_counter()
    de = fdsjax.solve_pairs(prob32, solver, key=jr.key(0), generations=gens)
    jax.block_until_ready(de.length)
    t_de = time.perf_counter() - t0

    with jax.enable_x64(True):
        prob, pairs = _f64(prob32), _f64(de)
        c0 = prob.threats.radar_center[0]
        r0 = prob.threats.radar_radius[0]

        @jax.jit
        def polished(centre, radius):
            q = _with_radar(prob, centre, radius)
            new, info = fdsjax.polish(q, pairs, steps=steps, starts=2)
            return new.key_points, new.length[0, 0], info.accepted[0, 0], new.trajectory[0, 0]

        t0 = time.perf_counter()
        kp, length, accepted, traj = jax.block_until_ready(polished(c0, r0))
        t_polish = time.perf_counter() - t0
        if not bool(accepted):
            raise SystemExit("the polish found no shorter route that passes the checks")

        def flown(kp):
            return fdsjax.polish_cost(prob, kp, mu=0.0)[0, 0]

        def flight(kp):
            ctrl = jnp.concatenate([pairs.control_points[0, 0, :2], kp[0, 0],
                                    pairs.control_points[0, 0, -1:]])
            return prob.report_basis @ ctrl

        def gaps(kp, theta):
            """g_s = R - (distance of segment s of the flown polyline to the centre); <= 0 outside."""
            return theta[3] - _segment_distance(theta[:3], flight(kp))

        def gap(kp, theta):
            return jnp.max(gaps(kp, theta))

        def over(kp):
            """The ceiling's constraint: highest point of the route - the key-point cap."""
            return jnp.max(flight(kp)[:, 2]) - prob.ceiling

        theta0 = jnp.concatenate([c0, r0[None]])
        g_len = jax.grad(flown)(kp).ravel()
        # A route that bends around the radar touches it along an arc: every segment within
        # ACTIVE_KM of the boundary is an active constraint with its own multiplier.
        g_all = np.asarray(gaps(kp, theta0))
        active = np.flatnonzero(g_all > g_all.max() - ACTIVE_KM)
        jx = jax.jacobian(gaps, argnums=0)(kp, theta0).reshape(g_all.size, -1)[active]
        jt = np.asarray(jax.jacobian(gaps, argnums=1)(kp, theta0))[active]
        g_over = jax.grad(over)(kp).ravel()
        ceiling_active = bool(abs(float(over(kp))) < 1e-3)
        # KKT at the polished route: grad L = -(sum_s lam_s grad g_s + nu grad over) (least
        # squares; the ceiling only where active); the ceiling does not move with the radar,
        # so dL*/dtheta = sum_s lam_s dg_s/dtheta.
        A = jnp.concatenate([jx.T] + ([g_over[:, None]] if ceiling_active else []), axis=1)
        # Non-negative least squares: contact multipliers are >= 0, and the contacts along an
        # arc are nearly dependent (plain least squares gives large multipliers of both signs).
        mult = jnp.asarray(nnls(np.asarray(A), -np.asarray(g_len))[0])
        lams = np.asarray(mult[: active.size])
        lam = float(lams.sum())
        kkt_residual = float(jnp.linalg.norm(g_len + A @ mult) / jnp.linalg.norm(g_len))
        grad = lams @ jt
        gap0 = float(gap(kp, theta0))
        eye = np.eye(4)
        eps = 1e-6
        fgaps = jax.jit(jax.vmap(gaps, in_axes=(None, 0)))
        fd_jt = ((np.asarray(fgaps(kp, theta0 + eps * eye))
                  - np.asarray(fgaps(kp, theta0 - eps * eye)))[:, active] / (2 * eps)).T
        fd_cost = lams @ fd_jt
        # The derivative itself, per active segment: dg_s/dtheta by jax.jacobian against FD.
        jac_err = (np.abs(jt - fd_jt).max(axis=0)
                   / np.maximum(np.abs(fd_jt).max(axis=0), 1e-12))
        # The optimum moved: re-polish with the radar shifted by +-h in x, y, z, R and at a few
        # radii, all in one vmapped call.
        radii = np.asarray(r0) + np.linspace(-1.0, 1.0, 5)
        scan = jnp.concatenate([jnp.broadcast_to(c0, (5, 3)), jnp.asarray(radii)[:, None]], axis=1)
        thetas = jnp.concatenate([theta0 + h_move * eye, theta0 - h_move * eye, scan])
        t0 = time.perf_counter()
        _, lens, accs, _ = jax.block_until_ready(jax.jit(jax.vmap(
            lambda th: polished(th[:3], th[3])))(thetas))
        t_fd = time.perf_counter() - t0
        lens, accs = np.asarray(lens), np.asarray(accs)
        fd_opt = (lens[:4] - lens[4:8]) / (2 * h_move)
        len_r, acc_r = lens[8:], accs[8:]
        accs = accs[:8]
        traj = np.asarray(traj)

    names = ["x", "y", "z", "R"]
    err_cost = jac_err
    err_opt = np.abs(grad - fd_opt) / np.maximum(np.abs(fd_opt), 1e-2)
    data = dict(
        machine=m, quick=args.quick, population=pop, generations=gens, polish_steps=steps,
        radar_center=RADAR[0], radar_radius=RADAR[1], de_length_km=float(de.length[0, 0]),
        polished_length_km=float(length), gradient=dict(zip(names, grad.tolist())),
        fd_same_key_points=dict(zip(names, fd_cost.tolist())), fd_step_km=eps,
        multipliers=lams, multiplier=lam, active_segments=int(active.size), ceiling_active=ceiling_active, kkt_residual=kkt_residual, radar_gap_km=gap0,
        fd_repolished=dict(zip(names, fd_opt.tolist())), fd_repolish_step_km=h_move,
        repolish_accepted=accs.tolist(), rel_err_same_key_points=dict(zip(names, err_cost.tolist())),
        rel_err_repolished=dict(zip(names, err_opt.tolist())),
        radius_scan=dict(radius=radii.tolist(), length=np.asarray(len_r).tolist(),
                         accepted=np.asarray(acc_r).tolist()),
        seconds=dict(de=t_de, polish_compile_and_run=t_polish, repolish_13=t_fd),
    )
    rows = [[n, f"{g:+.6f}", f"{a:+.6f}", f"{e:.1e}", f"{b:+.4f}", f"{f:.1e}"]
            for n, g, a, e, b, f in zip(names, grad, fd_cost, err_cost, fd_opt, err_opt)]
    md = [
        "# Sensitivity of a polished route to a radar (`experiments/sensitivity.py`)", "",
        f"One UAV, (5, 30, 1) → (95, 30, 1) km over flat ground; one radar at {RADAR[0]} km, "
        f"radius {RADAR[1]} km; key points capped at 3 km, so the route passes beside it. "
        f"DE (ADEA, population {pop}, {gens} generations): {float(de.length[0, 0]):.4f} km; "
        f"polished (float64, {steps} steps): {float(length):.4f} km.", "",
        "d length / d radar parameter (km per km) of the polished route: Σ_s λ_s ∂g_s/∂θ, with "
        "g_s = R − (distance of segment s of the flown polyline to the radar's centre) for the "
        f"{active.size} segments within {ACTIVE_KM * 1000:g} m of the boundary (the route bends "
        "around it) and λ_s their KKT multipliers (∇L = −Σ λ_s ∇g_s at the polished key points, "
        "non-negative least squares), every gradient by `jax.grad` (L: `fdsjax.polish_cost` with mu = 0, "
        f"the flown length). Σ λ_s = {lam:.4f} (the ceiling of the key points {'active, in the KKT system' if ceiling_active else 'inactive'}), KKT residual |∇L + λ∇g| / |∇L| = {kkt_residual:.1e}, route "
        f"{-gap0 * 1000:.2f} m outside the radar. Checked against central differences of every g_s "
        f"at the same key points (step {eps:g} km) and of the re-polished length (radar moved "
        f"by ±{h_move} km, the route polished again from the same DE route).", "",
        C.md_table(["radar parameter", "Σ λ_s ∂g_s/∂θ (jax.grad)", "Σ λ_s × FD of g_s",
                    "∂g_s/∂θ: jax vs FD, max rel. err", "FD, re-polished", "rel. err"], rows), "",
        f"Re-polished routes accepted: {int(accs.sum())} of {accs.size}. Times: DE "
        f"{t_de:.1f} s (with compile), first polish {t_polish:.1f} s (with compile), the 13 "
        f"re-polishes (8 differences, 5 radii) in one vmapped call {t_fd:.1f} s (with compile).", "",
    ]
    C.finish(out, md, data, lambda o: "![route and gradient]("
             f"{_figure(o, traj, radii, np.asarray(len_r), float(length), grad)})")
    return data


def _figure(out, traj, radii, len_r, length, grad):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1.6, 1]})
    (cx, cy, _), r = RADAR
    a.add_patch(plt.Circle((cx, cy), r, color="tab:red", alpha=0.2, label="radar (horizontal disc)"))
    a.plot(traj[:, 0], traj[:, 1], "k-", lw=1.5, label=f"polished route, {length:.3f} km")
    sc = 10.0 / max(np.hypot(grad[0], grad[1]), 1e-9)
    a.annotate("", xy=(cx + sc * grad[0], cy + sc * grad[1]), xytext=(cx, cy),
               arrowprops=dict(arrowstyle="->", color="tab:blue", lw=2))
    a.text(cx + sc * grad[0], cy + sc * grad[1],
           f" d length / d centre = ({grad[0]:+.3f}, {grad[1]:+.3f})", color="tab:blue")
    a.set_aspect("equal")
    a.set_xlabel("x (km)")
    a.set_ylabel("y (km)")
    a.legend(loc="lower left", fontsize=8)
    a.set_title("route and the gradient of its length in the radar's centre")
    b.plot(radii, len_r, "ko", label="re-polished length")
    b.plot(radii, length + grad[3] * (radii - RADAR[1]), "b-",
           label=f"tangent, jax.grad d/dR = {grad[3]:.3f}")
    b.set_xlabel("radar radius R (km)")
    b.set_ylabel("polished length (km)")
    b.legend(fontsize=8)
    return C.savefig(fig, out / "sensitivity.png")


if __name__ == "__main__":
    main()
