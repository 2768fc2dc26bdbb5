"""Several devices: the pair axis (or a seed axis) split over a device mesh (`jax.sharding`).

`solve_pairs` is one jit-compiled program over every UAV–mission-point pair, each pair's DE
independent of the others; placing the UAV axis of its inputs on a 1-D `Mesh` with a
`NamedSharding` lets XLA's partitioner (GSPMD) run each device's pairs on that device. Results
equal the single-device run (tested on 8 virtual CPU devices). The same holds for a batch of
seeds (`solve_pairs_seeds`) or any other leading axis a caller vmaps over.

Across hosts: call ``jax.distributed.initialize()`` on every host first; ``jax.devices()`` then
lists every host's devices and the same code runs unchanged (see the README).
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._pairs import PairsProblem, PairsSolution, solve_pairs
from ._xla import SEARCH_OPTIONS, filter_jit

__all__ = ["device_mesh", "pair_mesh", "shard_pairs_problem", "solve_pairs_seeds",
           "solve_pairs_sharded"]

AXIS = "shard"


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every device, ``jax.devices()``)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), (AXIS,))


def pair_mesh(n_uavs: int, devices=None) -> Mesh | None:
    """The mesh `plan()` splits its pair search over: the largest number of ``devices``
    (default: every local device of the default backend) that divides the UAV count, or None
    when that is one device (nothing to split). The split is bit-identical to one device."""
    devs = list(jax.local_devices() if devices is None else devices)
    d = max((k for k in range(1, len(devs) + 1) if n_uavs % k == 0), default=1)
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
    """`solve_pairs` with the pair axis split over ``mesh`` (default every device)."""
    mesh = device_mesh() if mesh is None else mesh
    return solve_pairs(shard_pairs_problem(problem, mesh), solver, key=key,
                       generations=generations)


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
