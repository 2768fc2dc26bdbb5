"""The path cost of one UAV–mission-point pair (Algorithm 1 plus threats, terrain, turns).

What is optimised is what flies: threats and terrain are evaluated on the flown
trajectory ``B @ control_points`` (cubic B-spline, Section 4.3), not on the key points.

    fitness = range_cost                                   (Alg. 1, as printed)
            + w_threat  · ∫ threat ds                      (Eq. 8–10 along the trajectory)
            + w_terrain · ∫ max(0, min_clearance − clearance) ds
            + w_turn    · Σ max(0, cos α_i − cos(180° − max_turn))  (120°–180° rule, Fig. 5)
            + w_terrain · ∫ max(0, z − ceiling) ds

Algorithm 1 (0.15·dist1 + 0.15·dist2 + 0.2·dist3 + 0.5·dist4): dist1 = |U − A|,
dist2 = Σ |k_{i+1} − k_i|, dist3 = |U − T|, dist4 = Σ_i (|k_i − U| + |k_i − T|).
Line 11 of the printed algorithm reads ``Auxi(i,3) − Target(3)`` in the second root;
we read it as ``Crtp(i,3)`` like the other two coordinates (configs/README.md).

Every term is a.e. differentiable in the key points (max(0, ·), sqrt away from zero),
so `jax.grad` of `path_fitness` is finite.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._contract import ANGLE_TOL_DEG, REL_TOL
from ._domain import PairDomain, control_points, genes_to_key_points, turn_cosines

__all__ = ["PathWeights", "PathReport", "range_cost", "path_terms", "path_fitness", "path_objectives",
           "path_report"]


class PathWeights(eqx.Module):
    """Weights of the path-cost terms (array leaves, so they can be vmapped over)."""

    threat: Float[Array, ""]
    terrain: Float[Array, ""]
    turn: Float[Array, ""]
    max_turn_deg: Float[Array, ""]


class PathReport(eqx.Module):
    """What a user wants to know about one flown path, besides its fitness.

    length: flown length of the trajectory polyline (length unit); fitness: the path cost;
    range_cost: Algorithm 1's value; threat: ∫ threat ds; min_clearance: smallest height
    above the terrain along the trajectory; radar_intrusion / nofly_intrusion: any
    trajectory sample inside a radar / no-fly zone; max_turn_deg: largest turn (180° − α)
    at the control polygon's vertices; above_ceiling: the trajectory exceeds the ceiling;
    feasible: no intrusion, clearance ≥ min_clearance, turns within the limit, under the
    ceiling.
    """

    length: Float[Array, ""]
    fitness: Float[Array, ""]
    range_cost: Float[Array, ""]
    threat: Float[Array, ""]
    min_clearance: Float[Array, ""]
    radar_intrusion: Bool[Array, ""]
    nofly_intrusion: Bool[Array, ""]
    max_turn_deg: Float[Array, ""]
    above_ceiling: Bool[Array, ""]
    feasible: Bool[Array, ""]


def _norm(v):
    # sqrt(0) has an infinite derivative; the tiny floor keeps gradients finite.
    return jnp.sqrt(jnp.sum(v * v, axis=-1) + 1e-12)


def range_cost(start, aux, key_points, target) -> Float[Array, ""]:
    """Algorithm 1: 0.15·dist1 + 0.15·dist2 + 0.2·dist3 + 0.5·dist4."""
    dist1 = _norm(start - aux)
    dist2 = jnp.sum(_norm(key_points[1:] - key_points[:-1]))
    dist3 = _norm(start - target)
    dist4 = jnp.sum(_norm(key_points - start) + _norm(key_points - target))
    return 0.15 * dist1 + 0.15 * dist2 + 0.2 * dist3 + 0.5 * dist4


def path_terms(dom: PairDomain, key_points, basis, terrain, threats, weights: PathWeights):
    """All terms of one path; returns (fitness, trajectory [S, 3], dict of terms).

    The trajectory is computed as ``[3, S]`` rows x, y, z (``ctrl.T @ B.T``): with the
    long sample axis contiguous, XLA vectorises the per-sample threat, terrain and length
    terms; the ``[S, 3]`` layout made the same arithmetic ~2x slower on CPU.
    """
    ctrl = control_points(dom, key_points)
    x, y, z = ctrl.T @ basis.astype(ctrl.dtype).T
    seg = jnp.sqrt((x[1:] - x[:-1]) ** 2 + (y[1:] - y[:-1]) ** 2 + (z[1:] - z[:-1]) ** 2 + 1e-12)
    # Trapezoidal weights: each sample carries half of each adjacent segment.
    ds = jnp.concatenate([seg[:1] * 0.5, 0.5 * (seg[1:] + seg[:-1]), seg[-1:] * 0.5])
    traj = jnp.stack([x, y, z], axis=-1)
    threat_s = threats.costs(traj)
    clearance = z - terrain.height(jnp.stack([x, y], axis=-1))
    deficit = jnp.maximum(dom.min_clearance - clearance, 0.0)
    over = jnp.maximum(z - dom.ceiling, 0.0)
    cosines = turn_cosines(ctrl)
    cos_lim = jnp.cos(jnp.pi - jnp.deg2rad(weights.max_turn_deg))
    turn_excess = jnp.maximum(cosines - cos_lim, 0.0)
    rc = range_cost(dom.start, dom.aux, key_points, dom.target)
    threat = jnp.sum(threat_s * ds)
    fitness = (
        rc
        + weights.threat * threat
        + weights.terrain * jnp.sum((deficit + over) * ds)
        + weights.turn * jnp.sum(turn_excess)
    )
    terms = dict(
        ctrl=ctrl,
        length=jnp.sum(seg),
        range_cost=rc,
        threat=threat,
        clearance=clearance,
        cosines=cosines,
        turn_excess=turn_excess,
        over=over,
    )
    return fitness, traj, terms


def path_fitness(genes, dom: PairDomain, basis, terrain, threats, weights: PathWeights):
    """Fitness of one individual (genes in [0, 1]^{3K}) of one pair; NaN is mapped to +inf."""
    kp = genes_to_key_points(dom, genes, terrain)
    f, _, _ = path_terms(dom, kp, basis, terrain, threats, weights)
    return jnp.where(jnp.isnan(f), jnp.inf, f)


def path_objectives(genes, dom: PairDomain, basis, terrain, threats, weights: PathWeights):
    """The path fitness and MOGA's two objectives in one evaluation: ``(fitness, [range cost,
    penalties])`` where penalties = threat + terrain + ceiling + turn terms (their sum is the
    fitness). NaN → +inf in both."""
    kp = genes_to_key_points(dom, genes, terrain)
    f, _, t = path_terms(dom, kp, basis, terrain, threats, weights)
    f = jnp.where(jnp.isnan(f), jnp.inf, f)
    o = jnp.stack([t["range_cost"], f - t["range_cost"]])
    return f, jnp.where(jnp.isnan(o), jnp.inf, o)


def path_report(genes, dom: PairDomain, basis, terrain, threats, weights: PathWeights):
    """Evaluate one individual on the (dense) basis; returns (PathReport, key points, trajectory)."""
    kp = genes_to_key_points(dom, genes, terrain)
    f, traj, t = path_terms(dom, kp, basis, terrain, threats, weights)
    radar_s, nofly_s = threats.inside_any(traj)
    radar_in, nofly_in = jnp.any(radar_s), jnp.any(nofly_s)
    # 180° − α with α = arccos(cos α); the largest turn is at the largest cosine.
    max_turn = 180.0 - jnp.rad2deg(jnp.arccos(jnp.max(t["cosines"])))
    min_clear = jnp.min(t["clearance"])
    above = jnp.any(t["over"] > 0)
    feasible = (
        ~radar_in
        & ~nofly_in
        # The plan contract's tolerances (_contract), as the route checks and the verifier.
        & (min_clear >= dom.min_clearance - REL_TOL * jnp.maximum(1.0, jnp.abs(dom.min_clearance)))
        & (max_turn <= weights.max_turn_deg + ANGLE_TOL_DEG)
        & ~above
    )
    rep = PathReport(
        length=t["length"],
        fitness=jnp.where(jnp.isnan(f), jnp.inf, f),
        range_cost=t["range_cost"],
        threat=t["threat"],
        min_clearance=min_clear,
        radar_intrusion=radar_in,
        nofly_intrusion=nofly_in,
        max_turn_deg=max_turn,
        above_ceiling=above,
        feasible=feasible,
    )
    return rep, kp, traj
