"""Several devices: the pair search split over them, or a seed axis (`jax.sharding`).

`split_search` / `SplitSearch` (what `plan()` and `fdsjax run` use; `solve_pairs_sharded`
calls it): `solve_pairs` with its pairs split over a 1-D `Mesh` and **no collective** in any
program. One program (`_search_slots`) searches a batch of slots, a pair in its own domain or
a growth rung of a pair, its slot axis split by `jax.shard_map` (each device its own slots,
nothing exchanged); the host runs stage 0, picks the pairs domain growth re-searches as
`solve_pairs`' loop picks them, runs their rung searches, keeps each pair's shortest feasible
rung, and one small program on the first device (`_finish_slots`) assembles the solution. Any pair count splits (slots padded to a multiple of
the devices); one compile serves every device. The DE is `solve_pairs`' bit for bit (genes,
histories, routes, lengths, rungs: tests/test_shard.py, Experiment 2 and the demo with growth,
over 3 and 8 devices), but XLA rounds the device-side report of a pair (its float32 fitness,
range cost and clearance) differently in a batch of another size: those may differ by an ulp
(Experiment 2 at its full settings over 2 devices: 2 of 64 pairs' fitness).

`shard_pairs_problem` (placing the UAV axis of a problem on a mesh, so GSPMD partitions the one
`solve_pairs` program) is kept for callers that jit `solve_pairs` inside their own programs; its
partitioned program holds XLA CPU collectives (the growth loop's stop condition and selection),
which deadlocked on a busy machine (round 9). `solve_pairs_seeds` splits a seed axis the same
way (no growth collective crosses seeds).

Across hosts: call ``jax.distributed.initialize()`` on every host first; ``jax.devices()`` then
lists every host's devices and the same code runs unchanged (see the README).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._pairs import PairsProblem, PairsSolution, solve_pairs
from ._xla import SEARCH_OPTIONS, clip, filter_jit, where

__all__ = ["SplitSearch", "device_mesh", "pair_mesh", "shard_pairs_problem", "solve_pairs_seeds",
           "solve_pairs_sharded", "split_search"]

AXIS = "shard"


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every device, ``jax.devices()``)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), (AXIS,))


#: `pair_mesh` gives every device at least this many searched pairs (a smaller search is not
#: split: each call's slots are padded to the device count, and a pair or two per device
#: would pay the split's host steps for nothing).
MIN_PAIRS_PER_DEVICE = 4


def pair_mesh(n_pairs: int, devices=None) -> Mesh | None:
    """The mesh `plan()` splits its pair search over (`split_search`): ``devices`` (default
    every local device of the default backend), at most one per `MIN_PAIRS_PER_DEVICE` of the
    ``n_pairs`` searched pairs, or None when that is one device (nothing to split). Any pair
    count splits (the slots are padded to a multiple of the devices)."""
    devs = list(jax.local_devices() if devices is None else devices)
    d = min(len(devs), n_pairs // MIN_PAIRS_PER_DEVICE)
    return None if d <= 1 else device_mesh(devs[:d])


def _put(x, mesh: Mesh, split: bool):
    spec = PartitionSpec(AXIS) if split else PartitionSpec()
    return jax.device_put(x, NamedSharding(mesh, spec))


def shard_pairs_problem(problem: PairsProblem, mesh: Mesh) -> PairsProblem:
    """``problem`` with its UAV axis (starts, vmax, candidates) split over ``mesh`` and every other leaf
    replicated. The UAV count must be a multiple of the mesh size."""
    n, size = problem.n_uavs, mesh.devices.size
    if n % size:
        raise ValueError(f"the UAV axis ({n}) must be a multiple of the mesh size ({size})")
    problem = jax.tree_util.tree_map(
        lambda x: _put(x, mesh, False) if isinstance(x, jax.Array) else x, problem
    )
    problem = eqx.tree_at(lambda p: (p.starts, p.vmax), problem,
                          (_put(problem.starts, mesh, True), _put(problem.vmax, mesh, True)))
    if problem.candidates is not None:  # [N, K]: its UAV axis split the same way
        problem = eqx.tree_at(lambda p: p.candidates, problem,
                              _put(problem.candidates, mesh, True))
    return problem


def solve_pairs_sharded(problem: PairsProblem, solver, *, key, generations: int,
                        mesh: Mesh | None = None) -> PairsSolution:
    """`solve_pairs` with the pairs split over ``mesh`` (default every device), with no
    collective (`SplitSearch`; any pair count: the slots are padded). The same results as
    `solve_pairs` (tests/test_shard.py), the device-side report's float32 values (fitness,
    range cost, clearance) up to rounding where domain growth runs in several chunks."""
    mesh = device_mesh() if mesh is None else mesh
    return SplitSearch(problem, solver, key=key, generations=generations, mesh=mesh)(
        problem, solver, key=key, generations=generations)


@filter_jit(options=SEARCH_OPTIONS)  # the pair search's options
def _seeds(problem, solver, keys, generations: int):
    return jax.vmap(lambda k: solve_pairs(problem, solver, key=k, generations=generations))(keys)


def solve_pairs_seeds(problem: PairsProblem, solver, *, keys, generations: int,
                      mesh: Mesh | None = None) -> PairsSolution:
    """`solve_pairs` for every key of ``keys`` (``[K]``) at once, the seed axis split over
    ``mesh`` (K a multiple of its size); leaves get a leading ``[K]`` axis."""
    mesh = device_mesh() if mesh is None else mesh
    if keys.shape[0] % mesh.devices.size:
        raise ValueError(f"the seed axis ({keys.shape[0]}) must be a multiple of the mesh size "
                         f"({mesh.devices.size})")
    problem = jax.tree_util.tree_map(
        lambda x: _put(x, mesh, False) if isinstance(x, jax.Array) else x, problem
    )
    return _seeds(problem, solver, _put(keys, mesh, True), generations)


# --- The collective-free split (what `plan()` and `fdsjax run` use) --------------------------
#
# `solve_pairs` is one program whose domain-growth loop stops on a condition over every pair and
# re-searches the pairs it selects among all of them. Split by GSPMD (`shard_pairs_problem`),
# both become XLA CPU collectives (all-reduce, all-gather), whose rendezvous aborted the process
# on a busy machine (round 9). `split_search` runs the same searches with no collective at all:
# one program searches a batch of "slots" (a pair in its own domain, or a growth rung of a
# pair), its slot axis split over the mesh by `jax.shard_map` (every device its own slots,
# nothing exchanged); the host runs stage 0, chooses the pairs to grow exactly as the loop does
# (the infeasible pairs of lowest fitness, `_pairs._solve_growing`), runs their rung searches
# and keeps each pair's shortest feasible rung. A slot's search depends only on its domain and
# key, so the results are `solve_pairs`' (tests/test_shard.py, bit for bit on the fields the plan
# uses). The slot count is padded to a multiple of the device count (any UAV count splits).


def _slots_local(problem, solver, key_data, grow, gpair, grung, goff, pair, kid, *, generations,
                 impl, n_all):
    from ._pairs import _domain, _search, _take, pair_domains

    doms = pair_domains(problem)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), doms)
    own = _take(flat, pair)  # stage 0: the pair's own domain, as `solve_pairs` builds it
    dom = own
    if problem.domain_growth and problem.growth.shape[0] > 0:
        # Growth: rung search kid[q] of the `_solve_growing` list, whose domains are built here
        # as there, one batch per stage of its rung searches (`gpair`, `grung`: stage
        # kid // slots, from rung search goff on: the same values at the same positions; a
        # domain's rounding may depend on its batch), then taken per slot.
        wide = jax.vmap(lambda u, v, m: _domain(problem, u, v, problem.pa * m))(
            flat.start[gpair], flat.target[gpair], problem.growth[jnp.maximum(grung - 1, 0)])
        wide = _take(wide, clip(kid - goff, 0, gpair.shape[0] - 1))
        dom = jax.tree_util.tree_map(lambda a, b: where(grow, b, a), own, wide)
    key = jr.wrap_key_data(key_data, impl=impl)
    base = where(grow, jr.key_data(jr.fold_in(key, n_all)), key_data)
    keys = jax.vmap(lambda i: jr.fold_in(jr.wrap_key_data(base, impl=impl), i))(kid)
    # `_search`'s outputs and the pair's auxiliary point (its control points: U, A, key points, T)
    return _search(problem, solver, dom, keys, generations) + (own.aux,)


@filter_jit(options=SEARCH_OPTIONS)
def _search_slots(problem, solver, key_data, grow, gpair, grung, goff, pair, kid,
                  generations: int, impl, mesh: Mesh):
    """Slot q searched in pair ``pair[q]``'s own domain (``grow`` False, key ``fold_in(key,
    kid[q])``) or (``grow``) as growth rung search ``kid[q]``: pair ``gpair[kid[q] - goff]`` in rung
    ``grung[kid[q] - goff]`` (key ``fold_in(fold_in(key, N·M), kid[q])``). `_pairs._search`'s outputs
    per slot, the slot axis split over ``mesh`` with no collective (``gpair``, ``grung``
    replicated)."""
    p_dyn, p_st = eqx.partition(problem, eqx.is_array)
    s_dyn, s_st = eqx.partition(solver, eqx.is_array)
    n_all = problem.n_uavs * problem.n_targets

    def local(p_dyn, s_dyn, key_data, grow, gpair, grung, goff, pair, kid):
        return _slots_local(eqx.combine(p_dyn, p_st), eqx.combine(s_dyn, s_st), key_data, grow,
                            gpair, grung, goff, pair, kid, generations=generations, impl=impl,
                            n_all=n_all)

    rep, split = PartitionSpec(), PartitionSpec(AXIS)
    return jax.shard_map(local, mesh=mesh, in_specs=(rep,) * 7 + (split, split),
                         out_specs=split, check_vma=False)(p_dyn, s_dyn, key_data, grow, gpair,
                                                           grung, goff, pair, kid)


class _Ends(eqx.Module):  # the domain fields `_pairs._finish` reads
    start: jax.Array
    target: jax.Array
    aux: jax.Array


@filter_jit(options=SEARCH_OPTIONS)
def _finish_slots(problem, out, aux):
    """The `PairsSolution` (`_pairs._finish`) of the searched pairs' results ``out`` (one row per
    searched pair) and auxiliary points ``aux``, on one device (a small program)."""
    from ._pairs import _finish, _searched_ids

    n, m = problem.n_uavs, problem.n_targets
    shape = (n, m, problem.starts.shape[-1])
    full = jnp.zeros((n * m,) + aux.shape[1:], aux.dtype).at[_searched_ids(problem)].set(aux)
    doms = _Ends(start=jnp.broadcast_to(problem.starts[:, None], shape),
                 target=jnp.broadcast_to(problem.targets[None], shape), aux=full.reshape(shape))
    flat = jax.tree_util.tree_map(lambda x: x.reshape((n * m,) + x.shape[2:]), doms)
    return _finish(problem, doms, flat, out)


def _slot_count(problem: PairsProblem, size: int) -> tuple[int, int]:
    """(slots per call, rung searches of the growth batch), static. Slots per call: `solve_pairs`'
    chunk (every pair where nothing grows), rounded up to a multiple of the device count; the
    growth batch: `_pairs._solve_growing`'s slots (1 without growth)."""
    from ._pairs import _chunks

    if problem.domain_growth and problem.growth.shape[0] > 0:
        n0, c = _chunks(problem)
        return size * -(-c // size), n0 * c
    return size * -(-problem.n_searched // size), 1


class SplitSearch:
    """`solve_pairs` split over ``mesh`` with no collective (`_search_slots`), compiled once
    for ``problem``'s shapes; call it as ``solve_pairs``: ``(problem, solver, key=,
    generations=)`` with the same shapes and static fields (a new ``candidates`` array, a new
    key: `plan()`'s candidate repair)."""

    def __init__(self, problem: PairsProblem, solver, *, key, generations: int, mesh: Mesh,
                 compile=None):
        self.mesh, self.generations = mesh, generations
        self.size = mesh.devices.size
        self.slots, self.batch = _slot_count(problem, self.size)
        self.impl = jr.key_impl(key)
        self._compile, self._finish = compile, None
        self._held = None  # (problem, solver, both replicated over the mesh): the last call's
        self.finish_compile_s = 0.0  # the small program assembling the solution (first call)
        if compile is None:  # the jitted functions themselves (compiled on first call, cached)
            self._search = _search_slots
            return
        z = lambda k: np.zeros(k, np.int32)
        args = self._args(problem, solver, key, False, z(self.batch), z(self.batch), 0,
                          z(self.slots), z(self.slots))
        self._search = compile(_search_slots, *args, generations, self.impl, mesh)

    def _args(self, problem, solver, key, grow, gpair, grung, goff, pair, kid, rep_args=None):
        rep = NamedSharding(self.mesh, PartitionSpec())
        split = NamedSharding(self.mesh, PartitionSpec(AXIS))
        if rep_args is None:
            held = self._held
            if held is None or held[0] is not problem or held[1] is not solver:
                put_rep = lambda t: jax.tree_util.tree_map(
                    lambda x: jax.device_put(x, rep) if eqx.is_array(x) else x, t)
                held = self._held = (problem, solver, put_rep(problem), put_rep(solver))
            rep_args = (held[2], held[3], jax.device_put(np.asarray(jr.key_data(key)), rep))
        return (*rep_args, jax.device_put(np.bool_(grow), rep),
                *(jax.device_put(np.asarray(a, np.int32), rep) for a in (gpair, grung, goff)),
                *(jax.device_put(np.asarray(a, np.int32), split) for a in (pair, kid)))

    def _calls(self, problem, solver, key, grow, gpair, grung, goff, pair, kid):
        """The slots' results (numpy, host), every call dispatched before any is read."""
        c, n = self.slots, len(pair)
        runs, rep_args = [], None
        for s in range(0, n, c):
            part = [np.asarray(a[s:s + c]) for a in (pair, kid)]
            pad = c - len(part[0])
            part = [np.concatenate([a, np.full(pad, a[0], a.dtype)]) for a in part]
            args = self._args(problem, solver, key, grow, gpair, grung, goff, *part,
                              rep_args=rep_args)
            rep_args = args[:3]  # the problem replicated once, reused
            runs.append(self._search(*args, self.generations, self.impl, self.mesh))
        return jax.tree_util.tree_map(
            lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:n], *runs)

    def __call__(self, problem: PairsProblem, solver, *, key, generations: int) -> PairsSolution:
        from ._pairs import _growth_slots, _searched_ids

        if generations != self.generations:
            raise ValueError(f"compiled for {self.generations} generations, got {generations}")
        ids = _searched_ids(problem, np)
        p = ids.size
        zb = np.zeros(self.batch, np.int32)
        res = self._calls(problem, solver, key, False, zb, zb, 0, ids, ids)
        rep = res[2]
        fe, fi, length = (np.asarray(x) for x in (rep.feasible, rep.fitness, rep.length))
        rung = np.zeros(p, np.int32)
        g = problem.growth.shape[0]
        if problem.domain_growth and g > 0 and not fe.all():
            # `_solve_growing`'s selection and merge, on the host.
            _, b = _growth_slots(problem)
            sel = np.argsort(np.where(fe, np.inf, fi), kind="stable")[:b]
            k = int(np.count_nonzero(~fe[sel]))
            r = np.arange(k * g, dtype=np.int32)  # the rung searches of the k infeasible
            slot = sel[r // g]
            parts = []
            for st in range(0, r.size, self.batch):  # a stage's batch of rung domains
                idx = np.minimum(st + np.arange(self.batch), b * g - 1)
                gpair, grung = ids[sel[idx // g]], (idx % g + 1).astype(np.int32)
                rs = r[st:st + self.batch]
                parts.append(self._calls(problem, solver, key, True, gpair, grung, st,
                                         ids[slot[rs]], rs))
            grown = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)
            cur = np.where(fe, length, np.inf)
            score = np.where(grown[2].feasible, grown[2].length, np.inf)
            take = np.full(p, -1)
            for j in range(r.size):  # each pair's first shortest feasible rung
                if score[j] < cur[slot[j]]:
                    cur[slot[j]], take[slot[j]] = score[j], j
            hit = take >= 0
            res = jax.tree_util.tree_map(
                lambda o, x: np.where(hit.reshape((-1,) + (1,) * (o.ndim - 1)),
                                      x[np.maximum(take, 0)], o), res[:5], grown[:5]) + res[5:]
            rung = np.where(hit, np.maximum(take, 0) % g + 1, 0).astype(np.int32)
        first = self.mesh.devices.reshape(-1)[0]
        args = jax.device_put((problem, tuple(res[:5]) + (rung,), res[5]), first)
        if self._finish is None:
            t0 = time.perf_counter()
            self._finish = _finish_slots if self._compile is None else self._compile(
                _finish_slots, *args)
            self.finish_compile_s = time.perf_counter() - t0
        return self._finish(*args)


def split_search(problem: PairsProblem, solver, *, key, generations: int, mesh: Mesh,
                 compile=None) -> SplitSearch:
    """`SplitSearch` for ``problem`` (``compile``: how each of its two programs is compiled, e.g.
    `fdsjax._cache.compile_stage` (`plan()`): the search program here, the small finish program
    in the first call; default None: the jitted functions, compiled at their first call)."""
    return SplitSearch(problem, solver, key=key, generations=generations, mesh=mesh,
                       compile=compile)
