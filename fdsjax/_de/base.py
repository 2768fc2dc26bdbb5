"""The differential-evolution machinery shared by every solver (Section 2.2, Eq. 1-7).

A solver is an immutable :class:`AbstractSolver` Module whose array fields are its float
hyperparameters (so ``jax.vmap`` over solver instances works) and whose static fields are sizes
and names. It offers ``init(key, problem) -> State`` and ``step(key, state, problem) ->
(State, Info)``; :func:`solve` runs ``step`` in one ``lax.scan`` over the generations.

Everything is written for ONE problem (one population ``[NP, D]``); callers ``vmap`` over
problems, seeds or hyperparameters.

The operators, and the readings of the paper they fix:

- initial population (Eq. 1-2): uniform in the box, or ``NP`` draws of ``Problem.sample``;
- mutation (Eq. 3-5 and Algorithm 4): :func:`mutate` with per-individual strategy codes
  :data:`RAND_1` (I), :data:`TARGET_TO_BEST_2` (II), :data:`BEST_1` (III). Every strategy adds
  ONE scaled difference ``F * (x_r2 - x_r3)``; indices ``r1, r2, r3`` are mutually distinct and
  differ from ``i`` (:func:`draw_indices`). Eq. (4) and Eq. (5) print their difference as
  ``x_r1 - x_r2``; since ``(r1, r2, r3)`` is a uniformly random ordered triple, ``x_r2 - x_r3``
  is the same random vector, which lets all strategies share one difference;
- bound handling: :func:`reflect` mirrors out-of-box genes back into ``[lower, upper]``
  (periodically, so far overshoots land inside too);
- binomial crossover (Eq. 6): :func:`binomial_crossover` with a forced ``j_rand``; a gene comes
  from the mutant when ``rand < CR`` (strict, so ``CR = 0`` takes exactly the ``j_rand`` gene
  and ``CR = 1`` takes every gene; Eq. 6 prints ``<=``, which differs only when ``rand``
  equals ``CR`` exactly);
- greedy selection (Eq. 7): :func:`greedy_select`. The paper prints ``f(u) >= f(x)`` (a
  maximisation reading); fdsjax minimises and keeps the trial when ``f(u) <= f(x)`` (ties go to
  the trial, which lets a population drift across plateaus).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray, PyTree, Shaped, UInt32

from .._xla import clip, host_put, where

__all__ = [
    "BEST_1",
    "N_STRATEGIES",
    "RAND_1",
    "TARGET_TO_BEST_2",
    "AbstractSolver",
    "Info",
    "Problem",
    "Solution",
    "State",
    "binomial_crossover",
    "de_accept",
    "de_generation",
    "de_propose",
    "de_trials",
    "draw_distinct",
    "draw_indices",
    "evaluate",
    "greedy_select",
    "init_state",
    "initial_population",
    "mutate",
    "random_words",
    "reflect",
    "solve",
    "stable_ranks",
    "words_to_int",
    "words_to_normal",
    "words_to_uniform",
]

#: Strategy I of Algorithm 4, DE/rand/1 (Eq. 3): ``x_r1 + F (x_r2 - x_r3)``.
RAND_1 = 0
#: Strategy II of Algorithm 4, "DE/target-to-best/2" as printed there:
#: ``x_i + F (x_best - x_i) + F (x_r2 - x_r3)``. This is also DE/current-to-best/1 (Eq. 5).
TARGET_TO_BEST_2 = 1
#: Strategy III of Algorithm 4, DE/best/1 (Eq. 4): ``x_best + F (x_r2 - x_r3)``.
BEST_1 = 2
#: Length of :attr:`Info.strategy_counts`.
N_STRATEGIES = 3


def float_dtype():
    """The default float dtype (float32, or float64 under ``jax.enable_x64``)."""
    return jnp.result_type(float)


def as_float_array(x) -> Array:
    """Converter for float array fields: a strongly typed default-float array.

    Strong typing matters: a weakly typed leaf (from a Python float) and a strongly typed one
    have different abstract values, so mixing them between calls would recompile.
    """
    return host_put(x, float_dtype())


def concrete(x) -> np.ndarray | None:
    """``x`` as a numpy array when its value is known (not a tracer), else ``None``."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def check_int(name: str, value: object, minimum: int) -> int:
    """``value`` as an int ``>= minimum``, or a ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        kind = type(value).__name__
        raise ValueError(f"{name} must be an int, got {value!r} of type {kind}")  # noqa: TRY004
    if int(value) < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {int(value)}")
    return int(value)


def check_rates(name: str, value: Array, *, lo: float, hi: float | None) -> None:
    """Raise ``ValueError`` naming ``name`` when a concrete ``value`` leaves ``[lo, hi]``."""
    v = concrete(value)
    if v is None:  # traced (e.g. built inside vmap): nothing to check on the host
        return
    bad = ~np.isfinite(v) | (v < lo) | ((v > hi) if hi is not None else False)
    if np.any(bad):
        span = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be finite and in {span}, got {v.tolist()}")


# Random numbers. A generation draws ONE flat block of 32-bit words from its key, and the
# operators below take their slice of words as input: on CPU a flat `jr.bits` is several times
# cheaper (and much faster to compile) than separate `randint`/`uniform`/`permutation` calls on
# small 2-D shapes, and random numbers dominate a generation's cost when the objective is cheap.
# It also makes every operator a deterministic function that tests can feed with numpy words.


def random_words(key: PRNGKeyArray, shape: tuple[int, ...], *,
                 own_hash: bool = True) -> UInt32[Array, "*shape"]:
    """Uniform 32-bit words of the given shape: ``jr.bits(key, (prod(shape),), uint32)``
    reshaped, bit for bit (`_threefry_words` where it applies and `own_hash`, else
    ``jr.bits`` itself)."""
    n = math.prod(shape)
    if own_hash and _own_threefry(key):
        return _threefry_words(jr.key_data(key), n).reshape(shape)
    return jr.bits(key, (n,), dtype=jnp.uint32).reshape(shape)


def _own_threefry(key) -> bool:
    # A scalar new-style threefry2x32 key under partitionable threefry (JAX's default): the
    # case whose jr.bits `_threefry_words` reproduces.
    try:
        return (jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.shape == ()
                and str(jr.key_impl(key)) == "threefry2x32"
                and bool(jax.config.jax_threefry_partitionable))
    except (AttributeError, TypeError):
        return False


_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _threefry2x32(k0, k1, x0, x1):
    """The Threefry-2x32 hash, 20 rounds (Salmon et al. 2011, Random123), of the counter
    words ``(x0, x1)`` under the key ``(k0, k1)`` (uint32 arrays); returns ``(y0, y1)``.
    The arithmetic of JAX's own lowering, unrolled."""
    ks = (k0, k1, k0 ^ k1 ^ jnp.uint32(0x1BD11BDA))
    x0, x1 = x0 + ks[0], x1 + ks[1]

    def rotl(v, r):
        return jax.lax.shift_left(v, jnp.uint32(r)) | jax.lax.shift_right_logical(
            v, jnp.uint32(32 - r))

    for block in range(5):
        for r in _ROTATIONS[block % 2]:
            x0 = x0 + x1
            x1 = rotl(x1, r) ^ x0
        x0 = x0 + ks[(block + 1) % 3]
        x1 = x1 + ks[(block + 2) % 3] + jnp.uint32(block + 1)
    return x0, x1


def _threefry_words(k, n: int) -> UInt32[Array, " n"]:
    """``jr.bits(key, (n,), uint32)`` of a threefry2x32 key with data ``k`` ([2] uint32), for
    partitionable threefry: `_threefry2x32` of the 64-bit counters ``(0, i)``, ``i < n``, its
    two output words xor-ed. On CPU JAX lowers the hash's 5 blocks of rounds as a while loop
    whose every step writes its state to memory; unrolled, XLA fuses the whole hash into one
    loop (solve_pairs on Experiment 2: ~10 % less time, the same results bit for bit)."""
    k = jnp.asarray(k, jnp.uint32)

    def hash_():
        y0, y1 = _threefry2x32(k[0], k[1], jnp.zeros((n,), jnp.uint32),
                               jnp.arange(n, dtype=jnp.uint32))
        return y0 ^ y1

    # One pass of a while loop whose trip count XLA cannot see (min(k0 | 1, 1) is 1): its
    # result is one array in memory. Without it XLA fuses the hash into every consumer and
    # computes it again there (the rank comparisons of the group draw: 50x per word), and
    # the search ran ~1.5x slower; jax.lax.optimization_barrier did not prevent that.
    trips = jnp.minimum(k[0] | jnp.uint32(1), jnp.uint32(1)).astype(jnp.int32)
    _, out = jax.lax.while_loop(lambda c: c[0] < trips, lambda c: (c[0] + 1, hash_()),
                                (jnp.int32(0), jnp.zeros((n,), jnp.uint32)))
    return out


def words_to_uniform(words: UInt32[Array, "*s"], dtype=None) -> Float[Array, "*s"]:
    """Uniform floats in ``[0, 1)`` on the grid ``k / 2**24`` from the top 24 bits of each word."""
    dtype = float_dtype() if dtype is None else dtype
    return (words >> 8).astype(dtype) * jnp.asarray(2.0**-24, dtype)


def words_to_normal(words: UInt32[Array, "*s"], dtype=None) -> Float[Array, "*s"]:
    """Standard normal floats from the top 24 bits of each word, by the inverse CDF
    (``sqrt(2) erfinv(2u - 1)``, as ``jr.normal``) at the midpoints ``u = (k + 1/2) / 2**24``:
    never infinite, tails cut at ``|z| < 5.4``. It lets a generation's normal draws come
    from its one block of words instead of a random-number program of their own."""
    dtype = float_dtype() if dtype is None else dtype
    # 2u - 1 = (k - 2^23 + 1/2) / 2^23, exact in float32 (24 significant bits) and symmetric.
    k = (words >> 8).astype(jnp.int32) - 2**23
    x = (k.astype(dtype) + jnp.asarray(0.5, dtype)) * jnp.asarray(2.0**-23, dtype)
    return jnp.asarray(np.sqrt(2.0), dtype) * jax.lax.erf_inv(x)


def words_to_int(words: UInt32[Array, "*s"], n) -> Int[Array, "*s"]:
    """Integers in ``[0, n)`` as ``word % n`` (int32; ``n`` broadcasts against ``words``).

    The modulo bias is below ``n / 2**32`` (``< 1e-6`` for any population size in use); it buys
    one word per integer instead of ``jr.randint``'s two.
    """
    return (words % jnp.asarray(n, jnp.uint32)).astype(jnp.int32)


def stable_ranks(x: Shaped[Array, "*batch n"]) -> Int[Array, "*batch n"]:
    """The rank of each entry along the last axis, ties broken by position (a stable argsort's
    inverse): ``ranks[..., i] = #{j : x_j < x_i or (x_j == x_i and j < i)}``.

    Short rows use an ``O(n^2)`` comparison count, which vectorises and beats XLA's comparator
    sort on CPU by an order of magnitude for the population sizes DE uses; long rows use
    ``argsort``. Both give the same result. ``x`` must not contain NaN.
    """
    n = x.shape[-1]
    i = jnp.arange(n, dtype=jnp.int32)
    if n <= _PAIRWISE_RANK_MAX:
        xi, xj = x[..., :, None], x[..., None, :]
        before = (xj < xi) | ((xj == xi) & (i[None, :] < i[:, None]))
        return jnp.sum(before, axis=-1, dtype=jnp.int32)
    order = jnp.argsort(x, axis=-1, stable=True)
    flat = order.reshape(-1, n)
    ranks = jax.vmap(lambda o: jnp.zeros(n, jnp.int32).at[o].set(i))(flat)
    return ranks.reshape(x.shape)


_PAIRWISE_RANK_MAX = 128


class Problem(eqx.Module):
    """Minimise ``fn(x, args)`` over the box ``lower <= x <= upper``.

    Attributes:
        fn: the objective of ONE individual, ``fn(x: [D], args) -> scalar``. Static (hashed by
            identity): reuse the same function object between calls to avoid recompiling.
            Non-finite values (NaN, +-inf) count as +inf (a failed individual, never selected
            over a finite one).
        lower: lower bounds ``[D]`` (a leading batch axis is allowed when the problem is to be
            vmapped over, e.g. ``[pairs, D]``).
        upper: upper bounds, the same shape as ``lower``; ``lower <= upper``.
        args: any pytree handed to ``fn`` and ``sample``; array leaves are traced, so new
            values of the same shapes do not recompile.
        sample: draws ONE initial individual, ``sample(key, args) -> [D]`` (e.g. the feasible
            domain sampler of Algorithm 3). ``None``: uniform in the box (Eq. 1-2). Samples
            outside the box are reflected into it.
        objectives: optional, for multi-objective solvers (``MOGA``): ONE evaluation giving
            both the scalar fitness and the objective vector, ``objectives(x, args) ->
            (f: scalar, o: [M])``; the scalar must be ``fn(x, args)``. ``None``: a
            multi-objective solver ranks on ``fn`` alone (``M = 1``). Single-objective
            solvers ignore it.
        unit_box: static; ``True`` promises ``lower = 0`` and ``upper = 1`` (checked where they
            are concrete; the pair search's genes): :func:`reflect` then folds genes with a
            floor instead of ``jnp.mod``'s libm ``fmodf``, the same floats (`reflect`).
        batch_fn: optional, static: ``fn`` of a whole batch at once, ``batch_fn(x: [B, D],
            args) -> [B]`` (the same values as ``vmap(fn)`` up to float rounding), which
            :func:`evaluate` then calls instead of the vmap (the pair search's
            `path_fitness_batch`, whose intermediates keep the batch axis last). ``fn`` stays
            the one-individual objective (peers, reports, MOGA's objectives).
    """

    fn: Callable[[Float[Array, " D"], PyTree], Float[Array, ""]] = eqx.field(static=True)
    lower: Float[Array, "*batch D"] = eqx.field(converter=as_float_array)
    upper: Float[Array, "*batch D"] = eqx.field(converter=as_float_array)
    args: PyTree = None
    sample: Callable[[PRNGKeyArray, PyTree], Float[Array, " D"]] | None = eqx.field(
        static=True, default=None
    )
    objectives: Callable[[Float[Array, " D"], PyTree], tuple[Array, Array]] | None = eqx.field(
        static=True, default=None
    )
    unit_box: bool = eqx.field(static=True, default=False)
    batch_fn: Callable[[Float[Array, "B D"], PyTree], Float[Array, " B"]] | None = eqx.field(
        static=True, default=None
    )

    def __check_init__(self):
        if self.objectives is not None and not callable(self.objectives):
            kind = type(self.objectives).__name__
            raise ValueError(f"objectives must be callable or None, got {kind}")
        if not callable(self.fn):
            raise ValueError(f"fn must be callable, got {type(self.fn).__name__}")  # noqa: TRY004
        if self.sample is not None and not callable(self.sample):
            raise ValueError(f"sample must be callable or None, got {type(self.sample).__name__}")
        if self.lower.ndim < 1:
            raise ValueError(f"lower must have shape [D], got shape {self.lower.shape}")
        if self.lower.shape != self.upper.shape:
            raise ValueError(
                f"lower and upper must have the same shape, got {self.lower.shape} and "
                f"{self.upper.shape}"
            )
        lo, hi = concrete(self.lower), concrete(self.upper)
        if lo is not None and hi is not None:
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                raise ValueError("lower and upper must be finite")
            if np.any(lo > hi):
                where = np.argwhere(lo > hi)[0].tolist()
                raise ValueError(f"lower must be <= upper, but not at index {where}")
            if self.unit_box and not (np.all(lo == 0) and np.all(hi == 1)):
                raise ValueError("unit_box=True needs lower = 0 and upper = 1 everywhere")


class State(eqx.Module):
    """The state of a DE run between generations.

    Attributes:
        population: the individuals ``x_i(g)``, ``[NP, D]``, every one inside the box.
        fitness: ``f(x_i(g))``, ``[NP]``; non-finite objective values are stored as +inf.
        best_x: the population's best individual (lowest fitness; the first on ties), ``[D]``.
            Under greedy selection this is also the best individual ever seen.
        best_f: its fitness, a scalar; non-increasing over generations.
        generation: how many generations have been run (0 after ``init``).
        extra: a solver's own adaptive memory (a pytree of arrays, e.g. MSFDE's success
            counts); ``None`` for solvers without one.
    """

    population: Float[Array, "NP D"]
    fitness: Float[Array, " NP"]
    best_x: Float[Array, " D"]
    best_f: Float[Array, ""]
    generation: Int[Array, ""]
    extra: PyTree = None


class Info(eqx.Module):
    """What one generation reports (stacked over generations in :class:`Solution`).

    Attributes:
        best_f: the best fitness after the generation (best so far).
        mean_f: the population's mean fitness after the generation (+inf if any is +inf).
        strategy_counts: how many individuals used strategy I (DE/rand/1), II (target-to-best)
            and III (DE/best/1) this generation; a classic DE counts all of its population
            under its one strategy (current-to-best/1 under II, see :data:`TARGET_TO_BEST_2`).
            Solvers with another strategy pool count theirs (``MSFDE``: 4 strategies;
            ``MOGA``: 2 slots, individuals crossed over and individuals mutated).
    """

    best_f: Float[Array, ""]
    mean_f: Float[Array, ""]
    strategy_counts: Int[Array, " S"]


class Solution(eqx.Module):
    """The result of :func:`solve`.

    Attributes:
        best_x: the best individual found, ``[D]``.
        best_f: its fitness.
        history: best-so-far fitness after each generation, ``[G]`` (non-increasing).
        info: :class:`Info` stacked over generations (each leaf has a leading ``[G]`` axis).
        state: the final :class:`State`.
    """

    best_x: Float[Array, " D"]
    best_f: Float[Array, ""]
    history: Float[Array, " G"]
    info: Info
    state: State


class AbstractSolver(eqx.Module):
    """A population-based minimiser over a box: ``init`` then repeated ``step``.

    Every concrete solver has a static int field ``population`` (``NP``). It is not declared
    here so that each solver can order its own fields (``DE("best1")``).

    A solver either implements ``init`` and ``step`` itself, or (every fdsjax solver) the
    four parts they are made of, so that :func:`solve` can put the objective into its
    program ONCE:

    - ``initial(key, problem) -> x0``: generation 0's individuals, unevaluated;
    - ``start(x0, f0, e0) -> State``: the generation-0 state from their evaluation;
    - ``propose(key, state, problem) -> (trials, aux)``: a generation's trial individuals
      (the same number of rows as ``initial`` gives) and anything ``accept`` needs;
    - ``accept(state, trials, f, e, aux, problem) -> (State, Info)``: selection.

    ``evaluate(problem, x) -> (f, e)`` scores a batch (``e``: ``None``, or e.g. MOGA's
    objective vectors). ``init`` is ``start`` of the evaluated ``initial``, ``step`` is
    ``accept`` of the evaluated ``propose``.
    """

    def initial(self, key: PRNGKeyArray, problem: Problem) -> Float[Array, "B D"]:
        """Generation 0's individuals (Eq. 1-2), not yet evaluated."""
        return initial_population(key, problem, self.population)

    def evaluate(self, problem: Problem, x: Float[Array, "B D"]) -> tuple[Array, PyTree]:
        """``(fitness [B], extra)`` of a batch; ``extra`` is ``None`` unless a solver needs more
        than the scalar fitness (``MOGA``: the objective vectors)."""
        return evaluate(problem, x), None

    def start(self, x: Float[Array, "B D"], f: Float[Array, " B"], e: PyTree) -> State:
        """The generation-0 :class:`State` of the evaluated initial individuals."""
        return _with_best(x, f, jnp.array(0, dtype=jnp.int32))

    def propose(self, key: PRNGKeyArray, state: State, problem: Problem) -> tuple[Array, PyTree]:
        """One generation's trial individuals (mutation, crossover, bound handling) and the
        ``aux`` data that :meth:`accept` needs (e.g. the strategy codes)."""
        raise NotImplementedError(f"{type(self).__name__} implements init/step only")

    def accept(
        self, state: State, trials: Array, f: Array, e: PyTree, aux: PyTree, problem: Problem
    ) -> tuple[State, Info]:
        """Selection of the evaluated ``trials`` (``f``, ``e`` from :meth:`evaluate`)."""
        raise NotImplementedError(f"{type(self).__name__} implements init/step only")

    @property
    def fusable(self) -> bool:
        """Whether :func:`solve` may run this solver through ``initial/start/propose/accept``
        (the objective traced once): it implements them and not its own ``init``/``step``."""
        cls = type(self)
        return (cls.propose is not AbstractSolver.propose
                and cls.accept is not AbstractSolver.accept
                and cls.init is AbstractSolver.init and cls.step is AbstractSolver.step)

    def init(self, key: PRNGKeyArray, problem: Problem) -> State:
        """The generation-0 state: an initial population and its fitness."""
        x = self.initial(key, problem)
        return self.start(x, *self.evaluate(problem, x))

    def step(self, key: PRNGKeyArray, state: State, problem: Problem) -> tuple[State, Info]:
        """One generation: mutation, crossover, bound handling, selection."""
        trials, aux = self.propose(key, state, problem)
        f, e = self.evaluate(problem, trials)
        return self.accept(state, trials, f, e, aux, problem)


def _check_box(problem: Problem) -> None:
    if problem.lower.ndim != 1:
        raise ValueError(
            f"problem.lower must have shape [D] inside solve, got {problem.lower.shape}; "
            "to solve a batch of problems, jax.vmap over solve"
        )


def evaluate(problem: Problem, population: Float[Array, "NP D"]) -> Float[Array, " NP"]:
    """The fitness of every individual: ``vmap`` of ``problem.fn``; non-finite values → +inf.

    Failure is data: an objective that returns NaN or +-inf for an individual makes that
    individual the worst possible (+inf), instead of poisoning ``argmin`` and the means.
    (-inf is treated as a failure too rather than as an unbeatable optimum.)

    Args:
        problem: the problem whose ``fn`` and ``args`` are used.
        population: ``[NP, D]`` individuals.

    Returns:
        ``[NP]`` fitness values in the population's dtype, never NaN.
    """
    if problem.batch_fn is not None:
        f = problem.batch_fn(population, problem.args)
    else:
        f = jax.vmap(problem.fn, in_axes=(0, None))(population, problem.args)
    f = jnp.asarray(f)
    if f.shape != population.shape[:1]:
        raise ValueError(f"problem.fn must return a scalar per individual, got shape {f.shape[1:]}")
    f = f.astype(population.dtype)
    return where(jnp.isfinite(f), f, jnp.inf)


def reflect(
    x: Float[Array, "*shape D"], lower: Float[Array, " D"], upper: Float[Array, " D"], *,
    unit: bool = False,
) -> Float[Array, "*shape D"]:
    """Bound handling: mirror out-of-box genes back into ``[lower, upper]``.

    A gene ``d`` beyond a bound lands ``d`` inside it. Far overshoots are reflected
    periodically (the box is unfolded with period ``2 (upper - lower)``), then clipped against
    rounding. Genes already inside are returned unchanged, bit for bit. Non-finite genes go to
    a bound (``+inf → upper``, ``-inf → lower``) or, for NaN, to the box's centre. A box of
    zero width yields ``lower``.

    Args:
        x: genes, any leading shape, last axis ``D``.
        lower, upper: the box, ``[D]`` (broadcast against ``x``).
        unit: static; the caller promises ``lower = 0``, ``upper = 1`` (`Problem.unit_box`):
            the period is then 2 and the fold is `_mod2`, the same floats as ``jnp.mod``
            without its libm ``fmodf`` call per gene.

    Returns:
        genes of the same shape inside ``[lower, upper]``.
    """
    width = upper - lower
    period = 2 * width
    if unit:
        y = _mod2(x - lower)
    else:
        y = jnp.mod(x - lower, where(period > 0, period, 1))
    y = where(y > width, period - y, y)
    out = clip(lower + y, lower, upper)
    out = where((x >= lower) & (x <= upper), x, out)
    out = where(x == jnp.inf, upper, out)
    out = where(x == -jnp.inf, lower, out)
    return where(jnp.isnan(x), clip((lower + upper) / 2, lower, upper), out)


def _mod2(a: Float[Array, "*s"]) -> Float[Array, "*s"]:
    """``jnp.mod(a, 2)`` bit for bit, with a floor instead of ``fmodf``.

    ``jnp.mod`` is ``r = fmod(a, 2)`` (exact, the sign of ``a``), then ``r + 2`` where ``r < 0``.
    Here ``k = floor(a · 0.5)`` (``a · 0.5`` is exact for normal ``a``), and ``a − 2k`` is the
    same real number as that result, rounded once, so the same float:
    - ``a >= 0``: ``a − 2k`` lies in ``[0, 2)`` and is a multiple of ``a``'s ulp (``2k`` is an
      integer; ulp >= 2 makes ``a`` even and the result 0), so exact, as ``fmod``;
    - ``a < 0``, ``a / 2`` not an integer: ``2k = 2 trunc(a / 2) − 2``, so ``a − 2k`` is
      ``fmod(a, 2) + 2``, rounded once in both;
    - ``a · 0.5`` rounding to ``−0`` (a subnormal ``a``): ``a − 2k = a < 0``, and the fix-up
      ``+ 2`` gives ``fmod``'s ``a + 2``;
    - a zero result takes ``a``'s sign, as ``fmod`` (``−4`` gives ``−0``, ``a − 2k`` ``+0``);
    - NaN and ±inf give NaN in both (+inf: a NaN of the other sign; `reflect` maps ±inf and
      NaN to a bound or the centre anyway).
    Checked against ``jnp.mod`` under the search's options on every float32 in (−8, 8) and
    every 97th beyond (2.2e9 values; only +inf's NaN sign differs), and tests/test_de.py
    checks several ranges in full.
    """
    r = a - 2.0 * jnp.floor(a * 0.5)
    r = where(r < 0, r + 2.0, r)
    return where(r == 0, jnp.copysign(jnp.zeros_like(r), a), r)


def draw_indices(words: UInt32[Array, "NP 3"]) -> Int[Array, "NP 3"]:
    """For each individual ``i``, indices ``r1, r2, r3``: mutually distinct and all ``!= i``.

    Each row is uniform (up to the modulo bias of :func:`words_to_int`) over the
    ``(NP-1)(NP-2)(NP-3)`` ordered triples. Fixed shape and ``O(NP)``: ``r1`` is drawn from
    ``NP - 1`` values and stepped past ``i``; ``r2`` from ``NP - 2`` values stepped past the
    sorted ``{i, r1}``; ``r3`` from ``NP - 3`` values stepped past the sorted ``{i, r1, r2}``.

    Args:
        words: ``[NP, 3]`` uniform random 32-bit words (:func:`random_words`); ``NP >= 4``.

    Returns:
        ``[NP, 3]`` int32 indices (columns ``r1, r2, r3``).
    """
    n = words.shape[0]
    check_int("population", n, 4)
    i = jnp.arange(n, dtype=jnp.int32)
    u = words_to_int(words, jnp.array([n - 1, n - 2, n - 3], dtype=jnp.uint32))

    def skip(r, excluded_sorted):
        # Map r ∈ [0, n - k) onto [0, n) minus k excluded values: step past each, in order.
        for e in excluded_sorted:
            r = r + (r >= e)
        return r

    r1 = skip(u[:, 0], (i,))
    a, b = jnp.minimum(i, r1), jnp.maximum(i, r1)
    r2 = skip(u[:, 1], (a, b))
    lo, hi = jnp.minimum(a, r2), jnp.maximum(b, r2)
    r3 = skip(u[:, 2], (lo, a + b + r2 - lo - hi, hi))
    return jnp.stack([r1, r2, r3], axis=1)


def draw_distinct(words: UInt32[Array, "NP k"]) -> Int[Array, "NP k"]:
    """For each individual ``i``, ``k`` mutually distinct indices, all ``!= i``.

    The generalisation of :func:`draw_indices` to any ``k <= NP - 1`` (rand/2 needs five):
    column ``m`` is drawn from ``NP - 1 - m`` values and stepped past the sorted set of
    ``i`` and the ``m`` indices already drawn, so each row is uniform over ordered
    ``k``-tuples (up to the modulo bias of :func:`words_to_int`).

    Args:
        words: ``[NP, k]`` uniform random 32-bit words.

    Returns:
        ``[NP, k]`` int32 indices.
    """
    n, k = words.shape
    check_int("population", n, k + 1)
    taken = jnp.arange(n, dtype=jnp.int32)[:, None]
    out = []
    for m in range(k):
        r = words_to_int(words[:, m], n - 1 - m)
        excluded = jnp.sort(taken, axis=1)
        for e in range(m + 1):  # ascending excluded values: step past each in turn
            r = r + (r >= excluded[:, e])
        out.append(r)
        taken = jnp.concatenate([taken, r[:, None]], axis=1)
    return jnp.stack(out, axis=1)


def mutate(
    population: Float[Array, "NP D"],
    best_x: Float[Array, " D"],
    indices: Int[Array, "NP 3"],
    strategy: Int[Array, " NP"],
    F: Float[Array, " NP"],
) -> Float[Array, "NP D"]:
    """Mutant vectors ``v_i`` (Eq. 3-5, Algorithm 4), one strategy code per individual.

    ``v_i = base_i + F_i (x_r2 - x_r3)`` with ``base_i`` = ``x_r1`` (:data:`RAND_1`),
    ``x_i + F_i (x_best - x_i)`` (:data:`TARGET_TO_BEST_2`) or ``x_best`` (:data:`BEST_1`).

    Args:
        population: ``x(g)``, ``[NP, D]``.
        best_x: ``x_best(g)``, ``[D]``.
        indices: ``[NP, 3]`` from :func:`draw_indices` (columns ``r1, r2, r3``).
        strategy: ``[NP]`` strategy codes in ``{0, 1, 2}``.
        F: ``[NP]`` scale factors.

    Returns:
        ``[NP, D]`` mutants (not yet inside the box).
    """
    x = population
    f = F[:, None]
    s = strategy[:, None]
    base = where(
        s == RAND_1,
        x[indices[:, 0]],
        where(s == TARGET_TO_BEST_2, x + f * (best_x - x), best_x),
    )
    return base + f * (x[indices[:, 1]] - x[indices[:, 2]])


def binomial_crossover(
    words: UInt32[Array, "NP D1"],
    population: Float[Array, "NP D"],
    mutants: Float[Array, "NP D"],
    CR: Float[Array, " NP"],
) -> Float[Array, "NP D"]:
    """Binomial crossover, Eq. (6): gene ``j`` of trial ``i`` is the mutant's when
    ``rand_ij < CR_i`` or ``j = j_rand_i``, else the parent's.

    ``rand_ij`` is ``words[i, j]`` as a uniform in ``[0, 1)`` (:func:`words_to_uniform`) and
    ``j_rand_i = words[i, D] % D`` (:func:`words_to_int`), so every trial takes at least one
    mutant gene, and ``CR = 0`` takes exactly one.

    Args:
        words: ``[NP, D + 1]`` uniform random 32-bit words (:func:`random_words`).
        population: parents ``x(g)``, ``[NP, D]``.
        mutants: ``v(g + 1)``, ``[NP, D]``.
        CR: ``[NP]`` crossover rates in ``[0, 1]``.

    Returns:
        trial vectors ``u(g + 1)``, ``[NP, D]``.
    """
    d = population.shape[1]
    j_rand = words_to_int(words[:, d:], d)
    rand = words_to_uniform(words[:, :d], CR.dtype)
    take = (rand < CR[:, None]) | (jnp.arange(d) == j_rand)
    return where(take, mutants, population)


def greedy_select(
    population: Float[Array, "NP D"],
    fitness: Float[Array, " NP"],
    trials: Float[Array, "NP D"],
    trial_fitness: Float[Array, " NP"],
) -> tuple[Float[Array, "NP D"], Float[Array, " NP"]]:
    """Greedy selection, Eq. (7), read for minimisation: keep ``u_i`` when ``f(u_i) <= f(x_i)``.

    Returns:
        the next population and its fitness; no individual's fitness ever increases.
    """
    take = trial_fitness <= fitness
    return (
        where(take[:, None], trials, population),
        where(take, trial_fitness, fitness),
    )


def _with_best(population, fitness, generation) -> State:
    i = jnp.argmin(fitness)
    return State(population, fitness, population[i], fitness[i], generation)


def initial_population(key: PRNGKeyArray, problem: Problem, population: int) -> Float[Array, "NP D"]:
    """Generation 0's individuals (Eq. 1-2): uniform in the box or from ``problem.sample``,
    reflected into the box.
    """
    _check_box(problem)
    lower, upper = problem.lower, problem.upper
    (d,) = lower.shape
    if problem.sample is None:
        x = lower + words_to_uniform(random_words(key, (population, d)), lower.dtype) * (
            upper - lower
        )
    else:
        x = jax.vmap(problem.sample, in_axes=(0, None))(jr.split(key, population), problem.args)
        x = jnp.asarray(x)
        if x.shape != (population, d):
            raise ValueError(
                f"problem.sample must return one individual of shape ({d},), got {x.shape[1:]}"
            )
        x = x.astype(lower.dtype)
    return reflect(x, lower, upper, unit=problem.unit_box)


def init_state(key: PRNGKeyArray, problem: Problem, population: int) -> State:
    """Generation 0 (Eq. 1-2): ``NP`` individuals, uniform in the box or from ``problem.sample``.

    Args:
        key: a PRNG key.
        problem: the problem; ``lower``/``upper`` of shape ``[D]``.
        population: ``NP``.

    Returns:
        the initial :class:`State`.
    """
    x = initial_population(key, problem, population)
    return _with_best(x, evaluate(problem, x), jnp.array(0, dtype=jnp.int32))


def de_propose(
    key: PRNGKeyArray,
    state: State,
    problem: Problem,
    strategy: Int[Array, " NP"],
    F: Float[Array, " NP"],
    CR: Float[Array, " NP"],
) -> Float[Array, "NP D"]:
    """A DE generation's trials: mutation (:func:`mutate`), binomial crossover (Eq. 6) and
    reflection into the box, with per-individual strategy, ``F`` and ``CR``."""
    n, d = state.population.shape
    return de_trials(random_words(key, (n, 3 + d + 1)), state, problem, strategy, F, CR)


def de_trials(
    words: UInt32[Array, "NP D4"],
    state: State,
    problem: Problem,
    strategy: Int[Array, " NP"],
    F: Float[Array, " NP"],
    CR: Float[Array, " NP"],
) -> Float[Array, "NP D"]:
    """:func:`de_propose` given its random words, ``[NP, 3 + D + 1]`` (indices, crossover)."""
    _check_box(problem)
    x = state.population
    v = mutate(x, state.best_x, draw_indices(words[:, :3]), strategy, F)
    return reflect(binomial_crossover(words[:, 3:], x, v, CR), problem.lower, problem.upper,
                   unit=problem.unit_box)


def de_accept(
    state: State, trials: Float[Array, "NP D"], f: Float[Array, " NP"], strategy: Int[Array, " NP"]
) -> tuple[State, Info]:
    """Greedy selection (Eq. 7) of evaluated DE trials, and the generation's :class:`Info`."""
    pop, fit = greedy_select(state.population, state.fitness, trials, f)
    new = _with_best(pop, fit, state.generation + 1)
    counts = jnp.sum(strategy[:, None] == jnp.arange(N_STRATEGIES), axis=0, dtype=jnp.int32)
    return new, Info(best_f=new.best_f, mean_f=jnp.mean(fit), strategy_counts=counts)


def de_generation(
    key: PRNGKeyArray,
    state: State,
    problem: Problem,
    strategy: Int[Array, " NP"],
    F: Float[Array, " NP"],
    CR: Float[Array, " NP"],
) -> tuple[State, Info]:
    """One DE generation with per-individual strategy, ``F`` and ``CR``.

    Mutation (:func:`mutate`), binomial crossover (Eq. 6), reflection into the box,
    evaluation, greedy selection (Eq. 7): :func:`de_accept` of the evaluated
    :func:`de_propose`.

    Args:
        key: this generation's key.
        state: the current state.
        problem: the problem.
        strategy, F, CR: ``[NP]`` per-individual strategy codes, scale factors, crossover rates.

    Returns:
        the next state and this generation's :class:`Info`.
    """
    u = de_propose(key, state, problem, strategy, F, CR)
    return de_accept(state, u, evaluate(problem, u), strategy)


def _tree_where(cond, a, b):
    return jax.tree_util.tree_map(lambda x, y: where(cond, x, y), a, b)


def _solve_fused(solver: AbstractSolver, problem: Problem, keys, generations: int):
    """``G + 1`` passes of one scan body with ONE evaluation in it: pass 0 evaluates the initial
    individuals (key ``keys[0]``) and starts the state from them; pass ``g >= 1`` is generation
    ``g`` (key ``keys[g]``), as in ``init`` + ``G`` ``step`` calls.

    Pass 0's proposal (from a placeholder state at fitness +inf) is computed and discarded,
    and so are pass 0's ``accept``/``Info`` and later passes' ``start``: cheap next to the
    objective, which now appears once in the program instead of twice.
    """
    x0 = solver.initial(keys[0], problem)
    f0 = jnp.full(x0.shape[:1], jnp.inf, x0.dtype)
    if type(solver).evaluate is AbstractSolver.evaluate:
        e0 = None
    else:  # a solver with extra evaluation output (MOGA): its shapes, not traced into the program
        shape = jax.eval_shape(lambda x: solver.evaluate(problem, x)[1], x0)
        e0 = jax.tree_util.tree_map(lambda s: jnp.full(s.shape, jnp.inf, s.dtype), shape)

    def body(state, g):
        trials, aux = solver.propose(keys[jnp.maximum(g, 1)], state, problem)
        first = g == 0
        x = where(first, x0, trials)
        f, e = solver.evaluate(problem, x)
        stepped, info = solver.accept(state, x, f, e, aux, problem)
        return _tree_where(first, solver.start(x, f, e), stepped), info

    state, info = jax.lax.scan(body, solver.start(x0, f0, e0),
                               jnp.arange(generations + 1, dtype=jnp.int32))
    return state, jax.tree_util.tree_map(lambda a: a[1:], info)


@eqx.filter_jit
def _solve(solver: AbstractSolver, problem: Problem, key: PRNGKeyArray, generations: int):
    # One split for the initial population and every generation: each random-number call
    # site is a threefry program of its own, compiled for a fraction of a second or more.
    keys = jr.split(key, generations + 1)
    if solver.fusable:
        state, info = _solve_fused(solver, problem, keys, generations)
    else:

        def body(state, k):
            return solver.step(k, state, problem)

        state, info = jax.lax.scan(body, solver.init(keys[0], problem), keys[1:])
    return Solution(
        best_x=state.best_x, best_f=state.best_f, history=info.best_f, info=info, state=state
    )


def solve(
    solver: AbstractSolver, problem: Problem, *, key: PRNGKeyArray, generations: int
) -> Solution:
    """Minimise ``problem`` with ``solver`` for a fixed number of generations.

    One jit-compiled ``lax.scan`` over the generations (``generations`` is static; the
    solver's float hyperparameters and the problem's arrays are traced, so new values of the
    same shapes reuse the compiled code). With ``keys = jr.split(key, G + 1)``, the initial
    population uses ``keys[0]`` and generation ``g`` uses ``keys[g]``; the same key gives the
    same result bit for bit.

    For the fdsjax solvers (``solver.fusable``) the scan runs ``G + 1`` passes with one
    evaluation each: pass 0 evaluates the initial population, pass ``g`` generation ``g``,
    so the objective is compiled once rather than twice (``init`` and ``step``); the result
    is that of ``init`` followed by ``G`` calls of ``step`` (up to float rounding: the
    programs differ), and the budget is the same, ``NP + G NP`` evaluations.

    To solve many problems at once, ``jax.vmap`` over ``solve`` (e.g. over problems whose
    array leaves carry a leading pair axis, over keys, or over solver instances).

    Args:
        solver: an :class:`AbstractSolver` (``ADEA``, ``DE``, ``MSFDE``, ``MOGA``).
        problem: the :class:`Problem`; ``lower``/``upper`` of shape ``[D]``.
        key: a PRNG key.
        generations: number of generations ``G >= 1``.

    Returns:
        a :class:`Solution`.
    """
    if not isinstance(solver, AbstractSolver):
        kind = type(solver).__name__
        raise ValueError(f"solver must be an AbstractSolver, got {kind}")  # noqa: TRY004
    if not isinstance(problem, Problem):
        raise ValueError(f"problem must be a Problem, got {type(problem).__name__}")  # noqa: TRY004
    generations = check_int("generations", generations, 1)
    return _solve(solver, problem, key, generations)
