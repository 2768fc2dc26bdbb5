"""Clamped cubic B-spline basis matrices: the flown trajectory is ``B @ control_points``.

Section 4.3 of the paper smooths each pair's polyline ``L_ij = (U_i, Aux_i, k_1, ..., k_K, T_j)``
with a cubic B-spline whose control points are those trajectory points (Eq. 25-26). Eq. (25) and
the matrix of Eq. (26) are the *uniform* (unclamped) cubic segment basis, which on its own neither
starts at ``U_i`` nor ends at ``T_j``. fdsjax reads the spline as the **clamped** cubic B-spline
with uniform interior knots

    ``[0, 0, 0, 0, 1/(C-3), 2/(C-3), ..., (C-4)/(C-3), 1, 1, 1, 1]``   (C control points, C >= 4),

so the trajectory starts exactly at the UAV and ends exactly at the mission point. On every
segment whose eight surrounding knots are equally spaced (the interior segments, which exist for
C >= 8), this spline *is* Eq. (26): with the local parameter ``u`` of the segment,
``x(u) = [1, u, u^2, u^3] @ M @ [P_{i-3}, ..., P_i]`` (see :func:`uniform_segment_matrix`). Near
the ends the clamped knots replace Eq. (26) by the end-interpolating basis.

Everything here is host numpy in float64: the basis matrix depends only on the static sizes
``(C, S)`` and is built once (cached); :func:`bspline_eval` moves it to the device.
"""

from __future__ import annotations

import functools
import numbers

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["bspline_eval", "bspline_matrix", "uniform_segment_matrix"]

_DEGREE = 3


def _check_int(name: str, value: object, minimum: int) -> int:
    # bool is an Integral in Python, but `n_samples=True` is always a mistake.
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(  # noqa: TRY004 (the project reports all bad input as ValueError)
            f"{name} must be an int, got {value!r} of type {type(value).__name__}"
        )
    if int(value) < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {int(value)}")
    return int(value)


def _clamped_knots(n_control: int) -> np.ndarray:
    """The clamped cubic knot vector with uniform interior knots (length ``n_control + 4``)."""
    interior = np.arange(1, n_control - 3, dtype=np.float64) / (n_control - 3)
    return np.concatenate([np.zeros(4), interior, np.ones(4)])


def _basis(knots: np.ndarray, x: np.ndarray, degree: int, derivative: int) -> np.ndarray:
    """Cox-de Boor: ``derivative``-th derivative of all degree-``degree`` basis functions at ``x``.

    Returns ``[len(x), len(knots) - degree - 1]``. Terms with a zero-length knot span are 0
    (the usual 0/0 := 0 convention).
    """
    if derivative > degree:
        return np.zeros((x.size, knots.size - degree - 1))
    if degree == 0:
        lo, hi = knots[:-1], knots[1:]
        n0 = ((x[:, None] >= lo) & (x[:, None] < hi)).astype(np.float64)
        # The right end x = t[-1] would fall in no half-open span; it belongs to the last
        # non-degenerate span, so the curve is defined (and clamped) at t = 1.
        last = np.nonzero(hi > lo)[0][-1]
        at_end = x >= knots[-1]
        n0[at_end, :] = 0.0
        n0[at_end, last] = 1.0
        return n0
    lower = _basis(knots, x, degree - 1, max(derivative - 1, 0))
    left_den = knots[degree:-1] - knots[: -degree - 1]  # t_{i+p} - t_i
    right_den = knots[degree + 1 :] - knots[1:-degree]  # t_{i+p+1} - t_{i+1}
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_left = np.where(left_den > 0, 1.0 / left_den, 0.0)
        inv_right = np.where(right_den > 0, 1.0 / right_den, 0.0)
    if derivative == 0:
        left = (x[:, None] - knots[None, : -degree - 1]) * inv_left
        right = (knots[None, degree + 1 :] - x[:, None]) * inv_right
        return left * lower[:, :-1] + right * lower[:, 1:]
    # d/dt N_{i,p} = p (N_{i,p-1} / (t_{i+p} - t_i) - N_{i+1,p-1} / (t_{i+p+1} - t_{i+1})),
    # applied to the (derivative-1)-th derivatives of the degree-(p-1) basis.
    return degree * (inv_left * lower[:, :-1] - inv_right * lower[:, 1:])


@functools.lru_cache(maxsize=128)
def _bspline_matrix_cached(n_control: int, n_samples: int, derivative: int) -> np.ndarray:
    knots = _clamped_knots(n_control)
    t = np.linspace(0.0, 1.0, n_samples)
    out = _basis(knots, t, _DEGREE, derivative)
    if derivative == 0:
        # Clamping: the curve starts at P_0 and ends at P_{C-1}, exactly, not to rounding.
        out[0, :] = 0.0
        out[0, 0] = 1.0
        out[-1, :] = 0.0
        out[-1, -1] = 1.0
    out.flags.writeable = False  # shared by the cache: nobody may edit it in place
    return out


def bspline_matrix(n_control: int, n_samples: int, *, derivative: int = 0) -> np.ndarray:
    """Sampled clamped cubic B-spline basis (Section 4.3, Eq. 25-26), host numpy float64.

    The knot vector is ``[0,0,0,0, 1/(C-3), ..., (C-4)/(C-3), 1,1,1,1]`` and the samples are
    ``t = linspace(0, 1, n_samples)``, so ``bspline_matrix(C, S) @ P`` is the trajectory through
    ``S`` samples. Row 0 is exactly ``e_0`` and the last row exactly ``e_{C-1}``: the curve starts
    at the first control point and ends at the last one. Built by Cox-de Boor recursion.

    Args:
        n_control: number of control points ``C`` (>= 4).
        n_samples: number of samples ``S`` (>= 2), uniformly spaced in the parameter.
        derivative: 0 for positions, 1 or 2 (or 3) for the d/dt, d^2/dt^2 (d^3/dt^3) rows, with
            ``t`` in [0, 1]. At interior knots the third derivative is taken from the right.

    Returns:
        A read-only float64 array ``[n_samples, n_control]`` (cached per arguments; copy it
        before editing).

    Raises:
        ValueError: naming the argument, if an argument is not an int or out of range.
    """
    n_control = _check_int("n_control", n_control, 4)
    n_samples = _check_int("n_samples", n_samples, 2)
    derivative = _check_int("derivative", derivative, 0)
    if derivative > _DEGREE:
        raise ValueError(f"derivative must be in 0..{_DEGREE} for a cubic, got {derivative}")
    return _bspline_matrix_cached(n_control, n_samples, derivative)


def uniform_segment_matrix() -> np.ndarray:
    """The uniform cubic B-spline segment matrix ``M`` of Eq. (26), float64 ``[4, 4]``.

    ``[1, u, u^2, u^3] @ M`` are the four basis functions of Eq. (25) at local parameter
    ``u`` in [0, 1]: ``F_(0,3) .. F_(3,3)``, weighting ``P_0 .. P_3``.
    """
    return (
        np.array(
            [
                [1.0, 4.0, 1.0, 0.0],
                [-3.0, 0.0, 3.0, 0.0],
                [3.0, -6.0, 3.0, 0.0],
                [-1.0, 3.0, -3.0, 1.0],
            ]
        )
        / 6.0
    )


def bspline_eval(
    control_points: Float[Array, "C d"], n_samples: int, *, derivative: int = 0
) -> Float[Array, "S d"]:
    """Sample the clamped cubic B-spline with the given control points (Section 4.3).

    Written for one curve; ``jax.vmap`` it over pairs or individuals. The basis matrix comes
    from :func:`bspline_matrix` (built once per ``(C, S, derivative)`` on the host).

    Args:
        control_points: ``[C, d]`` control points (C >= 4), e.g. ``(U, Aux, k_1..k_K, T)``.
        n_samples: static number of samples ``S`` (>= 2).
        derivative: 0 for positions, 1 or 2 for derivatives with respect to ``t`` in [0, 1].

    Returns:
        ``[S, d]`` samples; for ``derivative=0`` the first row is exactly ``control_points[0]``
        and the last exactly ``control_points[-1]``.
    """
    if control_points.ndim != 2:
        raise ValueError(
            f"control_points must have shape [C, d], got shape {tuple(control_points.shape)}"
        )
    if jnp.issubdtype(control_points.dtype, jnp.floating):
        dtype = control_points.dtype
    else:
        dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
    basis = jnp.asarray(
        bspline_matrix(control_points.shape[0], n_samples, derivative=derivative), dtype=dtype
    )
    # HIGHEST: accelerators may otherwise run float32 matmuls in TF32/bf16, which would break the
    # exact start/end points and cost ~1e-3 relative accuracy on the flown path.
    return jnp.matmul(basis, control_points.astype(dtype), precision=jax.lax.Precision.HIGHEST)
