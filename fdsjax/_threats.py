"""Radar and no-fly-zone threats: Eq. (8)-(10) of the paper (Section 3.1).

Readings of the paper chosen here (also listed in ``configs/README.md``):

* **Radar volume = the full ball.** The paper draws radars as hemispheres but Eq. (9) is the plain
  3-D distance to the centre with no cut. A radar stands on the terrain (the paper's centres sit
  at ground level, z_r = 4-5), so the lower half of the ball lies mostly underground, where no
  path can go anyway; where it does not (a radar on a ridge above a valley) a UAV below the
  antenna but within range is still seen. So the threat volume, and :meth:`Threats.inside_radar`,
  is ``d_r < R_r`` with the full 3-D distance; there is no ``z >= z_r`` test.
* **Pole guard.** ``(k/d_r)^4`` is infinite at the radar centre. fdsjax evaluates
  ``(k / sqrt(d_r^2 + eps^2))^4`` with ``eps = 1e-3 * R_r``. This is finite and smooth everywhere,
  including exactly at the centre (value ``(k/eps)^4 = 1e12 (k/R_r)^4``, gradient 0); it differs
  from Eq. (8) by a relative factor ``(1 + eps^2/d_r^2)^-2``, i.e. by less than ``2 eps^2/d_r^2``
  (under 2e-4 once ``d_r > 0.1 R_r``). It is computed in units of ``R_r`` and without a square root,
  so neither the scale of the scenario nor the centre can make a NaN or overflow an
  intermediate. :meth:`Threats.create` requires ``k/R_r <= 1e3``, so the peak is at most 1e24 and
  the largest intermediate of its gradient about 1e30: far inside the float32 range even after
  summing over many samples.
* **No-fly zone = a vertical cylinder up to the absolute altitude ``height``.** ``d_z`` in
  Eq. (10) is the horizontal distance to the cylinder's axis; the zone counts where
  ``d_z < R_z`` and ``z <= height``. The cylinder stands on the terrain; its bottom face is not
  tested, since a point below the terrain is infeasible anyway, so this equals the reading
  ``terrain <= z <= height`` for every flyable point without needing the terrain here (and, unlike
  a bottom at ``z = 0``, stays right over terrain below sea level). The top face ``z = height``
  counts as inside. Eq. (10) is evaluated as ``1 / (1 + (d_z^2/R_z^2)^2)``: no square root, so it
  is smooth on the axis too.
* Both equations are discontinuous at the boundary (Eq. 8 jumps from ``(k/R_r)^4`` to 0, Eq. 10
  from 1/2 to 0), as in the paper; the boundary itself (``d = R``) is outside. Gradients are
  finite everywhere: on and outside the boundary they are 0.

Each threat function is written for one point and one threat; :class:`Threats` vmaps them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._xla import host_put, where

__all__ = ["RADAR_EPS_FRACTION", "RADAR_MAX_K_RATIO", "Threats", "nofly_threat", "radar_threat"]

RADAR_EPS_FRACTION = 1e-3
"""Pole guard: ``eps = RADAR_EPS_FRACTION * radius`` in ``(k / sqrt(d^2 + eps^2))^4``."""

_UNROLL = 32  # threats unrolled in Threats.costs; more go through a vmap of cost

RADAR_MAX_K_RATIO = 1e3
"""Largest ``k / radius`` that :meth:`Threats.create` accepts (keeps the guarded peak finite)."""


def _in_nofly(s2, z, height):
    """The one no-fly membership rule: ``s2 = d_z^2 / R_z^2 < 1`` and ``z <= height``."""
    return (s2 < 1.0) & (z <= height)


def radar_threat(
    point: Float[ArrayLike, " 3"],
    center: Float[ArrayLike, " 3"],
    radius: Float[ArrayLike, ""],
    k: Float[ArrayLike, ""],
) -> Float[Array, ""]:
    """Threat of one radar at one point, Eq. (8)-(9) with the pole guard.

    ``(k / sqrt(d^2 + eps^2))^4`` if ``d < radius`` else 0, with ``d`` the 3-D distance
    (Eq. 9) and ``eps = 1e-3 * radius`` (see the module docstring).

    Args:
        point: ``[3]`` position ``(x, y, z)``.
        center: ``[3]`` radar centre.
        radius: maximum scan radius ``R_r`` (> 0).
        k: threat degree ``k`` (> 0).

    Returns:
        The scalar threat value; finite, with a finite gradient, everywhere.
    """
    point, center = jnp.asarray(point), jnp.asarray(center)
    d2 = jnp.sum((point - center) ** 2)
    inside = d2 < radius**2
    # Double where: the branch that jnp.where discards still gets differentiated, so it is fed
    # a harmless value outside the ball.
    s2 = where(inside, d2 / radius**2, 0.0)
    # Squared ratio, not k^4 / (.)^2: keeps every intermediate of the value and its gradient
    # below ~1e30 even at the centre (a/b^2-style derivatives would reach 1e36).
    ratio = (k / radius) ** 2 / (s2 + RADAR_EPS_FRACTION**2)
    return where(inside, ratio**2, 0.0)


def nofly_threat(
    point: Float[ArrayLike, " 3"],
    center: Float[ArrayLike, " 2"],
    radius: Float[ArrayLike, ""],
    height: Float[ArrayLike, ""],
) -> Float[Array, ""]:
    """Threat of one no-fly cylinder at one point, Eq. (10).

    ``R^4 / (R^4 + d^4)`` if ``d < radius`` and ``z <= height`` else 0, with ``d`` the horizontal
    distance to the cylinder's axis (see the module docstring for the vertical extent).

    Args:
        point: ``[3]`` position ``(x, y, z)``.
        center: ``[2]`` axis position ``(x, y)``.
        radius: cylinder radius ``R_z`` (> 0).
        height: altitude of the cylinder's top.

    Returns:
        The scalar threat value in ``(1/2, 1]`` inside, 0 outside; finite gradient everywhere.
    """
    point, center = jnp.asarray(point), jnp.asarray(center)
    s2 = jnp.sum((point[:2] - center) ** 2) / radius**2
    inside = _in_nofly(s2, point[2], height)
    s2 = where(inside, s2, 0.0)
    return where(inside, 1.0 / (1.0 + s2**2), 0.0)


class Threats(eqx.Module):
    """All radars and no-fly zones of a scenario (Section 3.1), as arrays.

    ``R`` radars and ``Z`` no-fly zones; either may be 0. Build it with :meth:`create`, which
    validates; the fields are array leaves, so a ``Threats`` can be passed through ``jit``.

    Attributes:
        radar_center: ``[R, 3]`` radar centres.
        radar_radius: ``[R]`` scan radii ``R_r``.
        radar_k: ``[R]`` threat degrees ``k``.
        nofly_center: ``[Z, 2]`` cylinder axes ``(x, y)``.
        nofly_radius: ``[Z]`` cylinder radii ``R_z``.
        nofly_height: ``[Z]`` altitudes of the cylinder tops.
    """

    radar_center: Float[Array, "R 3"]
    radar_radius: Float[Array, " R"]
    radar_k: Float[Array, " R"]
    nofly_center: Float[Array, "Z 2"]
    nofly_radius: Float[Array, " Z"]
    nofly_height: Float[Array, " Z"]

    @classmethod
    def create(
        cls,
        radars: Sequence[tuple[Sequence[float], float, float]] = (),
        nofly: Sequence[tuple[Sequence[float], float, float]] = (),
        *,
        dtype=None,
    ) -> Threats:
        """Validate host values and build the arrays (host helper, not for use inside jit).

        Args:
            radars: ``[(center_xyz, radius, k), ...]``.
            nofly: ``[(center_xy, radius, height), ...]``.
            dtype: floating dtype of the arrays; default JAX's default float (float32 unless
                x64 is enabled).

        Returns:
            The ``Threats``.

        Raises:
            ValueError: naming the entry and field (``radars[1].radius``) when a value has the
                wrong shape, is not finite, or is not positive where it must be; or when
                ``k / radius > 1e3``.
        """
        if dtype is None:
            dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
        rc, rr, rk = [], [], []
        for i, entry in enumerate(radars):
            center, radius, k = _unpack(f"radars[{i}]", entry, ("center", "radius", "k"))
            rc.append(_vector(f"radars[{i}].center", center, 3))
            rr.append(_positive(f"radars[{i}].radius", radius))
            rk.append(_positive(f"radars[{i}].k", k))
            if rk[-1] / rr[-1] > RADAR_MAX_K_RATIO:
                raise ValueError(
                    f"radars[{i}].k must be at most {RADAR_MAX_K_RATIO:g} times the radius "
                    f"(got k={rk[-1]:g}, radius={rr[-1]:g}) so the guarded peak (k/eps)^4 "
                    "stays finite"
                )
        nc, nr, nh = [], [], []
        for i, entry in enumerate(nofly):
            center, radius, height = _unpack(f"nofly[{i}]", entry, ("center", "radius", "height"))
            nc.append(_vector(f"nofly[{i}].center", center, 2))
            nr.append(_positive(f"nofly[{i}].radius", radius))
            nh.append(_finite(f"nofly[{i}].height", height))

        def arr(values, shape):
            return host_put(np.asarray(values, dtype=np.float64).reshape(shape), dtype)

        return cls(
            radar_center=arr(rc, (len(rc), 3)),
            radar_radius=arr(rr, (len(rr),)),
            radar_k=arr(rk, (len(rk),)),
            nofly_center=arr(nc, (len(nc), 2)),
            nofly_radius=arr(nr, (len(nr),)),
            nofly_height=arr(nh, (len(nh),)),
        )

    @property
    def n_radars(self) -> int:
        """Number of radars ``R`` (static)."""
        return self.radar_radius.shape[0]

    @property
    def n_nofly(self) -> int:
        """Number of no-fly zones ``Z`` (static)."""
        return self.nofly_radius.shape[0]

    def radar_costs(self, point: Float[ArrayLike, " 3"]) -> Float[Array, " R"]:
        """Eq. (8) threat of each radar at one point."""
        fn = jax.vmap(radar_threat, in_axes=(None, 0, 0, 0))
        return fn(jnp.asarray(point), self.radar_center, self.radar_radius, self.radar_k)

    def nofly_costs(self, point: Float[ArrayLike, " 3"]) -> Float[Array, " Z"]:
        """Eq. (10) threat of each no-fly zone at one point."""
        fn = jax.vmap(nofly_threat, in_axes=(None, 0, 0, 0))
        return fn(jnp.asarray(point), self.nofly_center, self.nofly_radius, self.nofly_height)

    def cost(self, point: Float[ArrayLike, " 3"]) -> Float[Array, ""]:
        """Total threat at one point: the sum of Eq. (8) over radars and Eq. (10) over zones.

        0 when there are no threats. Finite, with a finite gradient, everywhere.
        """
        return jnp.sum(self.radar_costs(point)) + jnp.sum(self.nofly_costs(point))

    def costs(self, points: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch"]:
        """:meth:`cost` of every point of a ``[..., 3]`` batch: the fast path of the search.

        The same arithmetic (up to rounding: `costs_xyz`) as :func:`radar_threat` and
        :func:`nofly_threat`, written on the
        coordinate vectors ``x, y, z`` with one unrolled term per threat (up to
        ``_UNROLL`` threats), so XLA fuses it into one vectorised loop over the points. The
        plain broadcast ``[threat, point]`` form with a sum over the short threat axis ran
        ~15x slower on CPU, and a vmap of :meth:`cost` slower still.
        """
        points = jnp.asarray(points)
        flat = points.reshape(-1, 3)
        if self.n_radars + self.n_nofly > _UNROLL:
            return jax.vmap(self.cost)(flat).reshape(points.shape[:-1])
        return self.costs_xyz(flat[:, 0], flat[:, 1], flat[:, 2]).reshape(points.shape[:-1])

    def costs_xyz(self, x: Float[ArrayLike, "*batch"], y: Float[ArrayLike, "*batch"],
                  z: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
        """:meth:`costs` of the points with coordinates ``x, y, z`` (arrays of one shape, any
        layout: the search passes ``[samples, P·NP]``), the same arithmetic but for one
        reciprocal of each threat's squared radius, multiplied, instead of a division per point
        (the search's per-sample threat pass had 2 divisions per threat; equal up to float32
        rounding: Experiment 2's pair search gave the same fitness bit for bit, 3 % less CPU)."""
        x, y, z = jnp.asarray(x), jnp.asarray(y), jnp.asarray(z)
        if self.n_radars + self.n_nofly > _UNROLL:
            return self.costs(jnp.stack([x, y, z], axis=-1))
        total = jnp.zeros_like(x)
        for r in range(self.n_radars):
            c = self.radar_center[r]
            s2 = ((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) * (
                1.0 / self.radar_radius[r] ** 2)
            inside = s2 < 1.0
            ratio = (self.radar_k[r] / self.radar_radius[r]) ** 2 / (
                where(inside, s2, 0.0) + RADAR_EPS_FRACTION**2
            )
            total = total + where(inside, ratio * ratio, 0.0)
        for k in range(self.n_nofly):
            c = self.nofly_center[k]
            q = ((x - c[0]) ** 2 + (y - c[1]) ** 2) * (1.0 / self.nofly_radius[k] ** 2)
            inside = _in_nofly(q, z, self.nofly_height[k])
            q = where(inside, q, 0.0)
            total = total + where(inside, 1.0 / (1.0 + q * q), 0.0)
        return total

    def inside_any(self, points: Float[ArrayLike, "*batch 3"]) -> tuple[Bool[Array, "*batch"], Bool[Array, "*batch"]]:
        """(inside some radar, inside some no-fly zone) for every point of a batch."""
        points = jnp.asarray(points)
        flat = points.reshape(-1, 3)
        radar = jax.vmap(lambda p: jnp.any(self.inside_radar(p)))(flat)
        nofly = jax.vmap(lambda p: jnp.any(self.inside_nofly(p)))(flat)
        return radar.reshape(points.shape[:-1]), nofly.reshape(points.shape[:-1])

    def inside_radar(self, point: Float[ArrayLike, " 3"]) -> Bool[Array, " R"]:
        """Whether one point lies inside each radar's ball (``d_r < R_r``, Eq. 8-9)."""
        d2 = jnp.sum((jnp.asarray(point) - self.radar_center) ** 2, axis=-1)
        return d2 < self.radar_radius**2

    def inside_nofly(self, point: Float[ArrayLike, " 3"]) -> Bool[Array, " Z"]:
        """Whether one point lies inside each no-fly cylinder (``d_z < R_z``, ``z <= height``)."""
        point = jnp.asarray(point)
        s2 = jnp.sum((point[:2] - self.nofly_center) ** 2, axis=-1) / self.nofly_radius**2
        return _in_nofly(s2, point[2], self.nofly_height)


def _unpack(name: str, entry: object, fields: tuple[str, ...]) -> tuple:
    try:
        values = tuple(entry)  # type: ignore[arg-type]
    except TypeError:
        values = None
    if values is None or len(values) != len(fields):
        raise ValueError(f"{name} must be a tuple ({', '.join(fields)}), got {entry!r}")
    return values


def _vector(name: str, value: object, size: int) -> np.ndarray:
    try:
        vec = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {size} numbers, got {value!r}") from None
    if vec.shape != (size,):
        raise ValueError(f"{name} must have {size} coordinates, got shape {vec.shape}")
    if not np.all(np.isfinite(vec)):
        raise ValueError(f"{name} must be finite, got {vec.tolist()}")
    return vec


def _finite(name: str, value: object) -> float:
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a number, got {value!r}")  # noqa: TRY004
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if arr.ndim != 0:
        raise ValueError(f"{name} must be a single number, got shape {arr.shape}")
    x = float(arr)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x}")
    return x


def _positive(name: str, value: object) -> float:
    x = _finite(name, value)
    if not x > 0:
        raise ValueError(f"{name} must be positive, got {x}")
    return x
