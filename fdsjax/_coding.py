"""Code correction (Section 4.2.2, Rules 1 and 2, Figure 8): real codes → valid permutations.

Integer-coded individuals (e.g. the assignment of ``n`` UAVs to ``n_values`` mission points,
UAV ``i`` → mission point ``perm[i]``) become invalid after DE mutation and rounding: values
repeat or leave the range. Code correction maps ANY real code vector to a valid sequence of
distinct values in ``[0, n_values)``:

1. **Rounding.** Each code is rounded to the nearest integer (half to even) and clipped into
   ``[0, n_values - 1]``; a NaN code has no value and is *invalid*.
2. **Rule 1, mapping uniqueness.** A value held by several positions is kept by one of
   them: a *preferred* position first (``prefer``; in the assignment DE, the genes the
   mutation just changed), then the leftmost. Figure 8 reads "when differential individual
   1 is selected as the gene mapping of a newly added individual, the position ... in which
   the original ... 1 is located must be deleted": the mutated gene keeps its value and the
   gene that held it before gives it up. Every other position (a repeated or invalid
   value) is given a free value (one kept by no position); these positions take the free
   values in ascending order, left to right ("the other values are mapped in turn").
   Without ``prefer`` the leftmost copy wins (which, in a DE, undoes about half of all
   single-gene changes: the unchanged copy to the left wins back the value).
3. **Rule 2, mapping validity.** The invalid values are not kept in the individual: the
   corrected sequence is written back as its genes (:func:`codes_from_permutation`), so later
   mutations start from a valid code.

Figure 8's example (without ``prefer``) cannot be recovered from the text beyond "the invalid sequence individuals
are 0, 9, 5". With ``n = n_values = 8`` (values ``0..7``)::

    codes      3.2  0.4  9.0  5.0  5.4  1.0  6.6  2.0
    rounded    3    0    7    5    5    1    7    2      (9 is clipped to 7)
    kept       3    0    7    5    .    1    .    2      (the second 5 and second 7 repeat)
    free                          4         6            (values kept by nobody, ascending)
    corrected  3    0    7    5    4    1    6    2

Everything is fixed-shape (scatters and cumulative sums, ``O(n + n_values)``), so it jits and
vmaps over a population.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Real

from ._xla import clip, where

__all__ = ["codes_from_permutation", "correct_permutation"]


def correct_permutation(
    codes: Real[Array, " n"],
    n_values: int | None = None,
    prefer: Bool[Array, " n"] | None = None,
) -> Int[Array, " n"]:
    """Map a real code vector to ``n`` distinct integers in ``[0, n_values)`` (Rule 1).

    See the module docstring for the exact rule and a worked example. A code vector that is
    already a valid sequence of distinct values maps to itself.

    Args:
        codes: ``[n]`` real codes (any float or int dtype; NaN is invalid, ``+-inf`` clip to
            the ends of the range).
        n_values: the number of admissible values (mission points), ``>= n``; ``None`` means
            ``n`` (the result is a permutation of ``0..n-1``).
        prefer: ``[n]`` bool, optional: positions that win a repeated value before the
            others (the leftmost preferred one; then the leftmost other one).

    Returns:
        ``[n]`` int32 distinct values in ``[0, n_values)``.
    """
    codes = jnp.asarray(codes)
    if codes.ndim != 1:
        raise ValueError(f"codes must have shape [n], got {codes.shape}")
    n = codes.shape[0]
    if n_values is None:
        n_values = n
    if isinstance(n_values, bool) or not isinstance(n_values, (int, np.integer)):
        raise ValueError(f"n_values must be an int or None, got {n_values!r}")  # noqa: TRY004
    m = int(n_values)
    if m < n:
        raise ValueError(f"n_values must be >= len(codes) = {n}, got {m}")
    if n == 0:
        return jnp.zeros((0,), jnp.int32)
    if jnp.issubdtype(codes.dtype, jnp.floating):
        valid = ~jnp.isnan(codes)
        # Clip before rounding (same result, integer bounds) so huge codes and +-inf are safe.
        value = jnp.round(clip(where(valid, codes, 0), 0, m - 1)).astype(jnp.int32)
    else:
        valid = jnp.ones(n, bool)
        value = clip(codes, 0, m - 1).astype(jnp.int32)
    pos = jnp.arange(n, dtype=jnp.int32)
    if prefer is not None:
        prefer = jnp.asarray(prefer, bool)
        if prefer.shape != (n,):
            raise ValueError(f"prefer must have shape [{n}], got {prefer.shape}")
        rank = where(prefer, pos, pos + n)  # preferred positions first, then left to right
    else:
        rank = pos
    # first[v] = the winning rank holding value v (2n if none); invalid positions are dropped.
    first = jnp.full(m, 2 * n, jnp.int32).at[where(valid, value, m)].min(rank, mode="drop")
    keep = valid & (first[value] == rank)
    used = first < 2 * n
    # free_list[k] = the k-th smallest value nobody kept.
    free_rank = jnp.cumsum(~used) - 1
    free_list = (
        jnp.zeros(m, jnp.int32)
        .at[where(used, m, free_rank)]
        .set(jnp.arange(m, dtype=jnp.int32), mode="drop")
    )
    # The k-th position (left to right) that keeps nothing takes the k-th free value.
    need_rank = jnp.cumsum(~keep) - 1
    return where(keep, value, free_list[clip(need_rank, 0, m - 1)])


def codes_from_permutation(perm: Int[Array, " n"]) -> Float[Array, " n"]:
    """The genes to write back into an individual after correction (Rule 2).

    The corrected values themselves, as floats: :func:`correct_permutation` maps them back to
    ``perm`` exactly, and later mutations start from the valid code rather than the invalid one.

    Args:
        perm: ``[n]`` integer values (e.g. from :func:`correct_permutation`).

    Returns:
        ``[n]`` float codes in the default float dtype.
    """
    return jnp.asarray(perm).astype(jnp.result_type(float))
