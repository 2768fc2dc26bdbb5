"""fdsjax benchmarks: compile time, run time, evaluations/s and memory, against peers.

    python benchmarks/bench.py            # full run (about 10 min on an idle 2-core CPU)
    python benchmarks/bench.py --quick    # tiny budgets, seconds; what the test runs

Prints one table and writes it, with the machine it ran on, to ``benchmarks/results.md`` and
``benchmarks/results.json`` (``--out DIR`` elsewhere).

The rule, the same for every contestant (fdsjax on one device, fdsjax split over the host
devices, scipy, evosax): each runs in its own fresh process (a subprocess per case and per
peer; ``--in-process`` only for the test), compiles (fdsjax: ``--repeats`` times, each after
``jax.clear_caches()``; evosax once; scipy's objective once, untimed), makes one untimed call
(it moves the inputs), then ``--repeats`` timed calls (scipy: one DE call per pair), each to
``jax.block_until_ready``. Every call's wall time (``time.perf_counter``) and CPU time
(``time.process_time``: every thread of the process, XLA's own) are kept; a figure is a median
with its min-max, and ``cores`` = median CPU-s / wall, the cores a contestant kept busy. The
table gives every pair case's ratios against both peers and the floor, by wall time (its cores
against the peer's) and per CPU second (evaluations per CPU-s against the peer's), so a split
over 2 cores set against a peer on one is never hidden.

Cases:

- ``pairs_exp2``: ``solve_pairs`` on Experiment 2 (64 pairs, population 50, 500 generations);
- ``pairs_exp1_re52``: Experiment 1's one pair, 52 copies in one call (Table 3's Re = 52);
- ``pairs_exp2_sharded``: ``pairs_exp2`` split over the machine's cores as host devices (at most
  4, as ``fdsjax run``; the collective-free split `plan()` runs, `fdsjax.split_search`), in its
  own process under the same rule, and whether its routes are ``pairs_exp2``'s bit for bit;
- ``pairs_growth`` (not in the default set): ``solve_pairs`` with domain growth on 16 UAVs and
  16 mission points at random places (`scatter_scenario`, 256 pairs, population 30, 150
  generations), where a few pairs are infeasible after stage 0: the growth in chunks (the
  default, `fdsjax._pairs._chunks`) against one chunk of all the pairs
  (``growth_chunks = 1``), alternated in one process, and whether the results are bit-identical;
- ``pairs_chunks_row32`` (not in the default set): the same comparison on row32's pair stage
  (12 candidate pairs per UAV, 384 searched in 6 chunks of 64, no pair grown): what the
  chunks cost where nothing grows;
- ``plan_exp2``: ``plan()`` on Experiment 2 (pairs, assignment, checks), one device;
- ``plan_exp2_split``: the same with the machine's cores as host devices (at most 4), the pair
  search split over them as ``fdsjax run`` splits it;
- ``plan_rowN``: N UAVs in a row flying to N mission points in a row across the built-in DEM
  (the demo's threats, population 30, 150 generations, launches staggered by 18 s: see
  `row_scenario`), N = 8, 16, 32 (and 64 with ``--n64``):
  feasible?, total against the straight assignment (UAV i -> mission point i), gap to the
  assignment lower bound;
- ``plan_scatter32`` (not in the default set): 32 UAVs and 32 mission points at random
  places on the built-in DEM (`scatter_scenario`), where nearest-K candidate pairs are not
  trivially right.

Every plan case runs the scenario's ``planner.pair_candidates`` (``"auto"``: all pairs up to
16 mission points, else the 12 nearest per UAV), or ``--pair-candidates`` (``all`` or K);
the table says which (``pairs: K of M per UAV`` or ``all pairs``).

Peers, on the identical objective (fdsjax's jitted path cost of one pair) and budget (the
same population and generations), each timed in its own process on the problem of the pair
cases run (``scipy_exp2``, ``evosax_exp2``; ``..._exp1_re52``): scipy's
``differential_evolution`` (vectorised, one pair at a time as a scipy user would call it;
timed on ``--scipy-pairs`` pairs and scaled to all) and evosax's ``DifferentialEvolution`` (the
``bench`` extra; vmapped over the pairs on the default device, as a user would call it,
clipped to the box after ``ask``). Both evaluate the objective through XLA with its default
CPU threads, as fdsjax does: whatever cores their programs use, the ``cores`` column shows.
Ratios: fdsjax / peer time per generation, evaluations/s, evaluations per CPU second.

Floor: XLA's cost analysis of one path-cost evaluation (flops) and the compulsory bytes of a
generation's evaluation (its arguments and outputs) against this machine's measured ceilings
(an f32 matmul's flop rate, a large array update's memory bandwidth):
``floor = evaluations x max(flops / flop_rate, bytes / bandwidth)``; the table gives measured
time / floor (XLA's "bytes accessed", which charges every fusion boundary as memory traffic,
is recorded in results.json but not used). Peak memory: the case's process high-water RSS (each case runs in its own
process, except with ``--in-process``) and XLA's own estimate of the compiled program
(arguments + outputs + temporaries).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # runs from a clean checkout, installed or not
    sys.path.insert(0, str(ROOT))

FULL_CASES = ("pairs_exp2", "pairs_exp2_sharded", "pairs_exp1_re52", "plan_exp2",
              "plan_exp2_split", "plan_row8", "plan_row16", "plan_row32")


def _stats(xs) -> dict:
    xs = [float(x) for x in xs]
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


def _rss_mib() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return r / 1024 if sys.platform != "darwin" else r / 2**20


def machine() -> dict:
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    dev = jax.devices()[0]
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "devices": jax.device_count(),
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }


def _timed(fn, repeats: int, cpu: list | None = None, switches: list | None = None) -> list[float]:
    """Wall seconds of ``repeats`` calls ``fn(r)``, each to ``jax.block_until_ready``, after
    one untimed call ``fn(-1)`` (it moves the inputs). ``cpu``: a list that gets each call's
    CPU seconds (`time.process_time`: every thread of the process, XLA's included);
    ``switches``: each call's voluntary context switches (the process's threads going to sleep:
    XLA's intra-op threads waiting between the parallel partitions of its ops; a figure the
    machine's load does not change, unlike wall and CPU time)."""
    import jax

    jax.block_until_ready(fn(-1))  # moves the inputs; not counted
    out = []
    for r in range(repeats):
        v0 = resource.getrusage(resource.RUSAGE_SELF).ru_nvcsw
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(r))
        out.append(time.perf_counter() - t0)
        if cpu is not None:
            cpu.append(time.process_time() - c0)
        if switches is not None:
            switches.append(resource.getrusage(resource.RUSAGE_SELF).ru_nvcsw - v0)
    return out


def _cores(walls, cpus) -> float:
    """The cores a timed call kept busy on average: median of CPU-s / wall."""
    return statistics.median([c / w for c, w in zip(cpus, walls) if w > 0])


def ceilings(quick: bool) -> dict:
    """This machine's f32 matmul flop rate and memory bandwidth (medians of 5), with the cores
    each kept busy (``matmul_cores``, ``update_cores``: CPU-s / wall). Measured in the bench's
    main process (one host device, XLA's default CPU threads), where XLA spreads both programs
    over its threads (per-thread CPU time, round 15: the matmul and the update each ran on 3-4
    threads of the 2-core machine), so the ceilings are **both cores'**: the floor is the time
    the whole machine needs, for the one-device and the split rows alike."""
    import jax
    import jax.numpy as jnp

    n = 512 if quick else 1536
    a = jnp.ones((n, n), jnp.float32)
    mm = jax.jit(lambda x: x @ x)
    cm: list = []
    tm = _timed(lambda r: mm(a), 5, cm)
    size = (1 << 22) if quick else (1 << 25)
    x = jnp.ones(size, jnp.float32)
    up = jax.jit(lambda v: v * 1.0001 + 1.0)
    cb: list = []
    tb = _timed(lambda r: up(x), 5, cb)
    return {"flops_per_s": 2 * n**3 / statistics.median(tm),
            "bytes_per_s": 2 * 4 * size / statistics.median(tb),
            "matmul_cores": _cores(tm, cm), "update_cores": _cores(tb, cb)}


# --------------------------------------------------------------------------- scenarios


def _scenario(name: str, quick: bool, gens: int | None = None):
    import fdsjax

    s = fdsjax.load_scenario(ROOT / "configs" / f"{name}.toml")
    if quick:
        s = s.replace(planner=dataclasses.replace(s.planner, population=10, generations=4))
    elif gens:
        s = s.replace(planner=dataclasses.replace(s.planner, generations=gens))
    return s


#: The demo's threats, used by the row and scatter scenarios.
ROW_THREATS = {
    "radar": [
        {"center": [10, 15, 0.83], "radius": 4.0, "k": 4.0},
        {"center": [21, 17, 0.34], "radius": 4.5, "k": 4.5},
    ],
    "nofly": [{"center": [15, 10], "radius": 2.0, "height": 2.0}],
}

#: Departure stagger of the row scenarios (hours): UAV i may leave from i x this to 0.2 h later.
ROW_STAGGER_H = 0.005


def row_scenario(n: int, *, quick: bool = False):
    """N UAVs in a row (y = 2 km) flying to N mission points in a row (y = 29 km) across the
    built-in DEM, with the demo's radars and no-fly zone; population 30, 150 generations.

    UAV i's wait window is ``[i s, i s + 0.2]`` h with ``s = ROW_STAGGER_H`` (18 s): the
    launches are staggered. With one window ``[0, 0.2]`` for all, the timing rule (which sends
    every UAV as early as allowed; separation is left to the choice of assignment) launches all
    N at once, and where the threats funnel neighbouring routes together (0.84 km apart at
    N = 32) the straight assignment (UAV i -> mission point i) already breaks the 0.2 km
    separation 14 times at N = 32 (measured): a scenario no assignment search can make
    feasible. Staggered by 18 s (about 0.6 km along the route at 120 km/h), the straight
    assignment is feasible (closest approach 0.44 km at N = 32).
    """
    import fdsjax

    return fdsjax.Scenario.from_dict(_row_data(n, quick), base_dir=ROOT / "configs",
                                     source=f"row{n}")


def _row_data(n: int, quick: bool) -> dict:
    xs = [2 + 26 * i / max(n - 1, 1) for i in range(n)]
    return {
        "name": f"row{n}",
        "unit": "km",
        "min_separation": 0.2,
        "terrain": {"source": "builtin"},
        "airspace": {"min_clearance": 0.05},
        "planner": {
            "population": 10 if quick else 30,
            "generations": 4 if quick else 150,
            "key_points": 4,
            "pa": [2.0, 6.0, 0.3],
            "ceiling": 2.0,
            "aux_offset": [1.0, 0.0, 0.1],
            "samples": 48,
            "gradient_polish": False,
            "seed": 0,
        },
        "uav": [
            {"start": [x, 2.0, 1.3], "max_range": 80, "speed": [90, 150], "max_time": 1.0,
             "payload": 1, "wait": [ROW_STAGGER_H * i, ROW_STAGGER_H * i + 0.2]}
            for i, x in enumerate(xs)
        ],
        "target": [{"position": [x, 29.0, 1.15], "payload": 1} for x in xs],
        **ROW_THREATS,
    }


def scatter_scenario(n: int, *, seed: int = 0, quick: bool = False, pair_candidates="auto"):
    """N UAVs and N mission points at random places on the built-in DEM (seeded numpy draw,
    x in [2, 28] km, y in [2, 29] km, 0.3 km above the ground), with the row scenarios' threats
    and planner settings: where nearest-K candidate pairs are not trivially right (in a row,
    UAV i's nearest mission points hold its straight assignment). Points are drawn until each
    is 1 km outside every radar and the no-fly zone (horizontally) and 1 km from the other
    points of its kind; UAV i's launch window starts ``i x ROW_STAGGER_H`` as in the rows."""
    import numpy as np

    import fdsjax

    rng = np.random.default_rng(seed)
    threats = [(tuple(z["center"][:2]), z["radius"])
               for z in ROW_THREATS["radar"] + ROW_THREATS["nofly"]]

    def draw(k):
        pts = []
        while len(pts) < k:
            x, y = rng.uniform(2, 28), rng.uniform(2, 29)
            if all(np.hypot(x - cx, y - cy) > r + 1.0 for (cx, cy), r in threats) and all(
                    np.hypot(x - a, y - b) > 1.0 for a, b in pts):
                pts.append((float(x), float(y)))
        return pts

    starts, goals = draw(n), draw(n)
    data = _row_data(n, quick)
    data["name"] = f"scatter{n}"
    data["planner"]["pair_candidates"] = pair_candidates
    for i, (u, xy) in enumerate(zip(data["uav"], starts)):
        del u["start"]
        u.update(xy=list(xy), agl=0.3)
    data["target"] = [{"xy": list(xy), "agl": 0.3, "payload": 1} for xy in goals]
    return fdsjax.Scenario.from_dict(data, base_dir=ROOT / "configs", source=f"scatter{n}")


# --------------------------------------------------------------------------- the objective


def _pair_objective(problem):
    """fdsjax's path cost of one pair, ``fn(genes [D], args)``, and the args of every pair
    (leading axis = pair), exactly as `solve_pairs` builds them."""
    import jax

    from fdsjax import _pairs

    n, m = problem.n_uavs, problem.n_targets
    doms = _pairs.pair_domains(problem)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((n * m,) + x.shape[2:]), doms)
    shared = (problem.basis, problem.terrain, problem.search_threats, problem.weights)
    if hasattr(problem, "geom"):  # the search's between-sample geometry (issue 7)
        shared = shared + (problem.geom,)
    return _pairs._fitness, flat, shared


def _options() -> dict | None:
    """The XLA compile options of `solve_pairs` (fdsjax._xla: the stages' CPU options and the
    search's own), for the peers' programs and the floor's cost analysis: the program
    measured and the peers' objective compile as the search's does."""
    try:
        from fdsjax import solve_pairs

        return dict(solve_pairs.xla_options) or None
    except (ImportError, AttributeError):  # an older fdsjax
        pass
    try:
        from fdsjax._xla import compiler_options
    except ImportError:
        return None
    return compiler_options() or None


def _floor_per_eval(problem, ceil: dict, pop: int) -> dict:
    """XLA's flops per evaluation, from one batched evaluation of a whole generation (every
    pair x ``pop`` individuals, so shared tables count once per batch as they do in the
    search), and the time floor they imply on this machine.

    floor = max(flops / flop_rate, compulsory bytes / bandwidth), compulsory bytes = the
    batch's arguments and outputs (genes in, fitness out, the pair domains; the terrain
    tables are constants of the program, in cache across generations). XLA's "bytes accessed" is reported beside it but
    not used: it charges every fusion's operands as memory traffic (and a gather its whole
    table) although the intermediates of one evaluation stay in cache, so a floor built on it
    sits near the measured time and says nothing (it read "1.27x over floor" at 11.5x over
    the flops floor)."""
    import jax
    import jax.numpy as jnp

    fn, flat, shared = _pair_objective(problem)
    n_pairs = problem.n_uavs * problem.n_targets
    g = jnp.full((n_pairs, pop, problem.n_genes), 0.5, jnp.float32)
    per_pair = jax.vmap(lambda x, dom: fn(x, (dom, shared)), in_axes=(0, None))
    # Compiled as the search compiles it (XLA's default CPU pipeline, with YNNPACK fusions,
    # counted 28.1 kFLOP where the search's own program has 22.4 k).
    batch = jax.jit(jax.vmap(per_pair, in_axes=(0, 0)), compiler_options=_options())
    compiled = batch.lower(g, flat).compile()
    ca = compiled.cost_analysis()
    if isinstance(ca, list):  # older jax
        ca = ca[0]
    k = n_pairs * pop
    flops = float(ca.get("flops", 0.0)) / k
    accessed = float(ca.get("bytes accessed", 0.0)) / k
    try:
        m = compiled.memory_analysis()
        io = (m.argument_size_in_bytes + m.output_size_in_bytes) / k
    except Exception:  # noqa: BLE001 (not every backend reports it)
        io = (g.size * 4 + n_pairs * pop * 4) / k
    t_f, t_b = flops / ceil["flops_per_s"], io / ceil["bytes_per_s"]
    return {"flops": flops, "bytes": io, "bytes_accessed_xla": accessed,
            "seconds": max(t_f, t_b), "seconds_flops": t_f, "seconds_bytes": t_b,
            "seconds_bytes_accessed_xla": accessed / ceil["bytes_per_s"]}


def _memory(compiled) -> float | None:
    try:
        m = compiled.memory_analysis()
        return (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes) / 2**20
    except Exception:  # noqa: BLE001 (not every backend reports it)
        return None


# --------------------------------------------------------------------------- peers


def scipy_peer(problem, pop: int, gens: int, n_pairs: int) -> dict:
    """scipy DE on the first ``n_pairs`` pairs, one call per pair, vectorised objective."""
    import jax
    import numpy as np
    from scipy.optimize import differential_evolution

    fn, flat, shared = _pair_objective(problem)
    # Compiled with the XLA options fdsjax's own stages use, so the ratio compares solvers.
    batch = jax.jit(jax.vmap(fn, in_axes=(0, None)), compiler_options=_options())
    d = problem.n_genes
    times, cpus, nfev, nit, best = [], [], 0, 0, []
    for p in range(n_pairs):
        args = (jax.tree_util.tree_map(lambda x, p=p: x[p], flat), shared)

        count = [0]

        def objective(x, args=args, count=count):  # scipy: x is [D, S]
            count[0] += x.shape[1]  # scipy's nfev counts calls, not evaluations
            return np.asarray(batch(np.ascontiguousarray(x.T, np.float32), args), np.float64)

        rng = np.random.default_rng(p)
        objective(rng.random((d, pop)))  # compiles; not timed
        count[0] = 0
        t0, c0 = time.perf_counter(), time.process_time()
        r = differential_evolution(objective, [(0.0, 1.0)] * d, maxiter=gens, tol=0, atol=0,
                                   polish=False, init=rng.random((pop, d)), vectorized=True,
                                   updating="deferred", seed=p, mutation=(0.5, 1.0),
                                   recombination=0.7)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        nfev += count[0]
        nit += r.nit
        best.append(float(r.fun))
    total, total_cpu = sum(times), sum(cpus)
    return {"pairs": n_pairs, "seconds": total, "cpu_s": total_cpu, "cores": total_cpu / total,
            "run_s": _stats(times), "run_cpu_s": _stats(cpus), "evals": nfev,
            "evals_per_s": nfev / total, "evals_per_cpu_s": nfev / total_cpu,
            "seconds_per_generation_all_pairs": total / nit * (problem.n_uavs * problem.n_targets),
            "best": best}


def evosax_peer(problem, pop: int, gens: int, repeats: int) -> dict | None:
    """evosax DE vmapped over every pair, clipped to the box after ``ask``."""
    try:
        from evosax.algorithms import DifferentialEvolution
    except ImportError:
        return None
    import jax
    import jax.numpy as jnp
    import jax.random as jr

    fn, flat, shared = _pair_objective(problem)
    d = problem.n_genes
    es = DifferentialEvolution(population_size=pop, solution=jnp.zeros(d, jnp.float32))
    params = es.default_params
    n_pairs = problem.n_uavs * problem.n_targets

    def one(key, dom):
        k0, k1 = jr.split(key)
        x0 = jr.uniform(k0, (pop, d))
        f0 = jax.vmap(fn, in_axes=(0, None))(x0, (dom, shared))
        state = es.init(k1, x0, f0, params)

        def step(state, k):
            ka, kt = jr.split(k)
            x, state = es.ask(ka, state, params)
            x = jnp.clip(x, 0.0, 1.0)
            f = jax.vmap(fn, in_axes=(0, None))(x, (dom, shared))
            state, _ = es.tell(kt, x, f, state, params)
            return state, None

        state, _ = jax.lax.scan(step, state, jr.split(key, gens))
        return state.best_fitness

    run = jax.jit(lambda key: jax.vmap(one)(jr.split(key, n_pairs), flat),
                  compiler_options=_options())
    t0 = time.perf_counter()
    run = run.lower(jr.key(0)).compile()
    compile_s = time.perf_counter() - t0
    best, cpus, sw = [], [], []
    times = _timed(lambda r: best.append(run(jr.key(r + 1))) or best[-1], repeats, cpus, sw)
    evals = n_pairs * pop * (gens + 1)
    med, med_cpu = statistics.median(times), statistics.median(cpus)
    return {"pairs": n_pairs, "compile_s": compile_s, "run_s": _stats(times),
            "run_cpu_s": _stats(cpus), "cores": _cores(times, cpus), "evals": evals,
            "voluntary_switches_per_call": _stats(sw),
            "evals_per_s": evals / med, "evals_per_cpu_s": evals / med_cpu,
            "seconds_per_generation": med / gens,
            "mean_best": float(jnp.mean(jnp.where(jnp.isfinite(best[-1]), best[-1], jnp.nan)))}


# --------------------------------------------------------------------------- cases


def _fingerprint(sol) -> str:
    """A digest of a pair solution's genes, feasibility, lengths, routes, histories and rungs:
    equal digests, the same routes bit for bit (compared across the cases' processes)."""
    import hashlib

    import numpy as np

    h = hashlib.sha1()
    for f in ("genes", "feasible", "length", "trajectory", "history", "rung"):
        v = getattr(sol, f, None)
        if v is not None:
            h.update(f.encode() + np.ascontiguousarray(np.asarray(v)).tobytes())
    return h.hexdigest()[:16]


def _search_figures(problem, pop: int, gens: int, comp, comp_cpu, runs, cpus, sol, ceil,
                    k_best: int) -> dict:
    """The table's figures of one timed pair search (wall and CPU seconds per call)."""
    import numpy as np

    n_pairs = problem.n_uavs * problem.n_targets
    evals = n_pairs * pop * (gens + 1)
    med = statistics.median(runs)
    floor = _floor_per_eval(problem, ceil, pop)
    fit = np.asarray(sol.fitness)
    return {
        "pairs": n_pairs, "population": pop, "generations": gens, "evals": evals,
        "compile_s": _stats(comp), "compile_cpu_s": _stats(comp_cpu),
        "run_s": _stats(runs), "run_cpu_s": _stats(cpus), "cores": _cores(runs, cpus),
        "evals_per_s": _stats([evals / t for t in runs]),
        "evals_per_cpu_s": _stats([evals / c for c in cpus]),
        "seconds_per_generation": med / gens,
        "floor_s": evals * floor["seconds"], "eval_cost": floor,
        "over_floor": med / (evals * floor["seconds"]) if floor["seconds"] > 0 else None,
        "over_flops_floor": (med / (evals * floor["seconds_flops"])
                             if floor["seconds_flops"] > 0 else None),
        "mean_best": float(np.mean(fit[np.isfinite(fit)])) if np.isfinite(fit).any() else None,
        "feasible_pairs": int(np.asarray(sol.feasible).sum()),
        "best_first_pairs": [float(x) for x in fit.reshape(-1)[:k_best]],
        "fingerprint": _fingerprint(sol),
    }


def _pairs_case(problem, pop: int, groups: int, gens: int, args, ceil) -> dict:
    """`solve_pairs` on ``problem`` under the bench's rule (module docstring): ``repeats``
    compiles after ``jax.clear_caches()``, one untimed call, ``repeats`` timed calls."""
    import jax
    import jax.random as jr

    from fdsjax import ADEA, solve_pairs

    solver = ADEA(population=pop, groups=groups)
    compiled, out = _search_rule(
        lambda: solve_pairs.lower(problem, solver, key=jr.key(0), generations=gens).compile(),
        lambda fn, r: fn(problem, solver, key=jr.key(r + 1), generations=gens),
        problem, pop, gens, args, ceil)
    out["devices"] = 1
    out["xla_memory_mib"] = _memory(compiled)
    return out


def _search_rule(build, run, problem, pop: int, gens: int, args, ceil):
    """A pair search under the bench's rule: ``repeats`` builds (``build()``, each after
    ``jax.clear_caches()``: the compile figures), then `_timed` calls ``run(built, r)`` of the
    last build (key ``r + 1``); returns the build and `_search_figures` with the calls'
    voluntary context switches."""
    import jax

    comp, comp_cpu = [], []
    built = None
    for _ in range(args.repeats):
        jax.clear_caches()
        t0, c0 = time.perf_counter(), time.process_time()
        built = build()
        comp.append(time.perf_counter() - t0)
        comp_cpu.append(time.process_time() - c0)
    sols = []

    def call(r):
        sols.append(run(built, r))
        return sols[-1].fitness

    cpus, sw = [], []
    runs = _timed(call, args.repeats, cpus, sw)
    out = _search_figures(problem, pop, gens, comp, comp_cpu, runs, cpus, sols[0], ceil,
                          args.scipy_pairs)
    out["voluntary_switches_per_call"] = _stats(sw)
    return built, out


#: The problems of the pair cases (`_problem`), which the peers are timed on.
PEER_PROBLEM = {"pairs_exp2": "exp2", "pairs_exp2_sharded": "exp2",
                "pairs_exp1_re52": "exp1_re52"}


def _problem(name: str, quick: bool):
    """(problem, population, groups, generations) of a pair case's problem: ``exp2``
    (Experiment 2's 64 pairs) or ``exp1_re52`` (Experiment 1's pair, 52 copies)."""
    import equinox as eqx
    import jax.numpy as jnp

    from fdsjax import PairsProblem

    s = _scenario("experiment2" if name == "exp2" else "experiment1", quick)
    p = s.planner
    prob = PairsProblem.from_scenario(s)
    if name == "exp1_re52":
        re = 4 if quick else 52
        prob = eqx.tree_at(lambda q: (q.starts, q.vmax), prob,
                           (jnp.tile(prob.starts, (re, 1)), jnp.tile(prob.vmax, re)))
    return prob, p.population, p.groups, p.generations


def case_pairs_exp2(args, ceil) -> dict:
    return _pairs_case(*_problem("exp2", args.quick), args, ceil)


def _peer_case(peer: str, problem_name: str):
    def case(args, ceil):
        problem, pop, _, gens = _problem(problem_name, args.quick)
        if peer == "scipy":
            n_pairs = problem.n_uavs * problem.n_targets
            return scipy_peer(problem, pop, gens, min(args.scipy_pairs, n_pairs))
        return (evosax_peer(problem, pop, gens, args.repeats)
                or {"skipped": "evosax not installed (pip install -e .[bench])"})

    return case


#: The peers, each timed in its own process like every case: ``scipy_<problem>``,
#: ``evosax_<problem>`` (`PEER_PROBLEM`); the bench runs those of the pair cases it ran.
PEER_CASES = {f"{peer}_{prob}": _peer_case(peer, prob)
              for prob in ("exp2", "exp1_re52") for peer in ("scipy", "evosax")}


def _alternate(probs: dict, solver, gens: int, repeats: int):
    """Compile (after ``jax.clear_caches()``) and run `solve_pairs` on each of ``probs``,
    alternated: (first results, compile times, run times), each a dict by name. The first
    call of each (it also moves the inputs) is not timed."""
    import jax
    import jax.random as jr

    from fdsjax import solve_pairs

    comp = {n: [] for n in probs}
    compiled = {}
    for _ in range(repeats):
        for n, prob in probs.items():
            jax.clear_caches()
            t0 = time.perf_counter()
            compiled[n] = solve_pairs.lower(prob, solver, key=jr.key(0), generations=gens).compile()
            comp[n].append(time.perf_counter() - t0)

    def call(n, r):
        return compiled[n](probs[n], solver, key=jr.key(r), generations=gens)

    first = {n: jax.block_until_ready(call(n, 1)) for n in probs}
    runs = {n: [] for n in probs}
    for r in range(repeats):
        for n in probs:
            t0 = time.perf_counter()
            jax.block_until_ready(call(n, r + 2).fitness)
            runs[n].append(time.perf_counter() - t0)
    return first, comp, runs


def case_pairs_exp2_sharded(args, ceil) -> dict:
    """``pairs_exp2`` split over this machine's cores, each a host device (at most
    ``cli.CPU_DEVICES_MAX``, as ``fdsjax run``; the case's subprocess gets
    ``--xla_force_host_platform_device_count``, see `HOST_DEVICE_CASES`): the collective-free
    split `plan()` runs (`fdsjax.split_search`), under the same rule as every case (its compile
    time includes its first call, which runs the small program that assembles the solution).
    The parent compares its routes with ``pairs_exp2``'s (`_fingerprint`)."""
    import jax
    import jax.random as jr

    from fdsjax import ADEA
    from fdsjax._shard import device_mesh, split_search

    problem, pop, groups, gens = _problem("exp2", args.quick)
    k = jax.device_count()
    if k < 2:
        return {"error": "one device: run it through bench.py's own subprocess (not "
                         "--in-process), which sets --xla_force_host_platform_device_count"}
    solver = ADEA(population=pop, groups=groups)
    mesh = device_mesh(jax.devices()[:k])
    aot = lambda fn, *a: fn.lower(*a).compile()

    def build():  # the compile figure includes the first call (the assembly program)
        sp = split_search(problem, solver, key=jr.key(0), generations=gens, mesh=mesh,
                          compile=aot)
        jax.block_until_ready(sp(problem, solver, key=jr.key(0), generations=gens).fitness)
        return sp

    _, out = _search_rule(build, lambda sp, r: sp(problem, solver, key=jr.key(r + 1),
                                                  generations=gens),
                          problem, pop, gens, args, ceil)
    out["devices"] = k
    return out


def _chunks_case(s, args, **kw) -> dict:
    """`solve_pairs` on scenario ``s`` (``PairsProblem.from_scenario(s, **kw)``) in its
    automatic chunks (`fdsjax._pairs._chunks`) against one chunk (``growth_chunks = 1``),
    compile and run times alternated in one process, and whether the results are bit-identical."""
    import jax
    import numpy as np

    from fdsjax import ADEA, PairsProblem
    from fdsjax._pairs import _chunks

    p = s.planner
    chunked = PairsProblem.from_scenario(s, **kw)
    probs = {"chunked": chunked, "one_chunk": dataclasses.replace(chunked, growth_chunks=1)}
    solver = ADEA(population=p.population, groups=p.groups)
    gens = p.generations
    first, comp, runs = _alternate(probs, solver, gens, args.repeats)
    equal = all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(
        jax.tree_util.tree_leaves(first["chunked"]), jax.tree_util.tree_leaves(first["one_chunk"])))
    n0, c = _chunks(chunked)
    n_pairs = chunked.n_searched
    evals = n_pairs * p.population * (gens + 1)
    sol = first["chunked"]
    searched = np.ones(sol.fitness.shape, bool) if sol.searched is None else np.asarray(sol.searched)
    fit = np.asarray(sol.fitness)[searched]
    return {
        "pairs": n_pairs, "population": p.population, "generations": gens, "evals": evals,
        "chunks": n0, "chunk_slots": c, "grown": int((np.asarray(sol.rung) > 0).sum()),
        "compile_s": _stats(comp["chunked"]), "compile_one_chunk_s": _stats(comp["one_chunk"]),
        "run_s": _stats(runs["chunked"]), "run_one_chunk_s": _stats(runs["one_chunk"]),
        "evals_per_s": _stats([evals / t for t in runs["chunked"]]),
        "run_over_one_chunk": statistics.median(
            [a / b for a, b in zip(runs["chunked"], runs["one_chunk"])]),
        "equal_to_one_chunk": equal,
        "mean_best": float(np.mean(fit[np.isfinite(fit)])) if np.isfinite(fit).any() else None,
        "feasible_pairs": int(np.asarray(sol.feasible).sum()),
    }


def case_pairs_growth(args, ceil) -> dict:
    """Domain growth in chunks against one chunk (`growth_chunks = 1`: every growth stage a
    DE over as many slots as there are pairs), compile and run times alternated."""
    return _chunks_case(scatter_scenario(16, quick=args.quick), args, domain_growth=True)


def case_pairs_chunks_row32(args, ceil) -> dict:
    """row32's pair stage (its 12 candidate pairs per UAV, 384 searched, no pair grown) in
    its automatic chunks (6 of 64) against one chunk of 384: what the chunking costs where
    nothing grows."""
    return _chunks_case(row_scenario(32, quick=args.quick), args)


def case_pairs_exp1_re52(args, ceil) -> dict:
    return _pairs_case(*_problem("exp1_re52", args.quick), args, ceil)


def _plan_case(s, args, *, straight: bool) -> dict:
    import jax
    import numpy as np

    pc = getattr(args, "pair_candidates", None)
    if pc is not None:
        pc = pc if pc in ("all", "auto") else int(pc)
        pc = "all" if not isinstance(pc, str) and pc >= s.n_targets else pc  # K >= M: every pair
        s = dataclasses.replace(s, planner=dataclasses.replace(s.planner, pair_candidates=pc))

    from fdsjax import plan, plan_document
    from fdsjax._assign import evaluate_assignment

    comp, runs, warm = [], [], []
    stages: dict = {}
    doc = None
    for r in range(args.repeats):
        jax.clear_caches()
        timing: dict = {}
        result = plan(s, timing=timing)
        comp.append(timing["compile_s"])
        runs.append(timing["run_s"])
        t0 = time.perf_counter()
        timing2: dict = {}
        result = plan(s, timing=timing2)
        warm.append(time.perf_counter() - t0)
        for k, v in timing2["stages"].items():  # the warm run's split
            stages.setdefault(k, []).append(v["run_s"])
        doc = plan_document(result, s, timing=timing2)
    o = doc["objective"]
    out = {
        "uavs": s.n_uavs, "population": s.planner.population, "generations": s.planner.generations,
        "compile_s": _stats(comp), "run_s": _stats(runs), "warm_wall_s": _stats(warm),
        "warm_stage_run_s": {k: _stats(v) for k, v in stages.items()},
        "feasible": doc["feasible"], "n_violations": len(doc["violations"]),
        "total": o["total"], "lower_bound": o.get("lower_bound"),
        "gap_to_lower_bound": o.get("gap_to_lower_bound"), "chosen": o.get("chosen_method"),
        "methods": {m: v["total"] for m, v in (o.get("methods") or {}).items()},
        "exact_optimum": o.get("exact_optimum"),
        "pair_candidates": s.planner.pair_candidates,
        "candidates_per_uav": doc["pairs"].get("candidates_per_uav"),
        "pairs_searched": doc["pairs"].get("n_searched"),
        "devices": _pair_devices(s),
    }
    if straight:
        ident = np.arange(s.n_uavs, dtype=np.int32)
        out["straight_total"] = float(evaluate_assignment(result.problem, ident).total)
        out["at_least_straight"] = out["total"] <= out["straight_total"] + 1e-6
    return out


def _pair_devices(s) -> int:
    """The devices `plan()` splits the pair search of ``s`` over (1: no split)."""
    from fdsjax import PairsProblem
    from fdsjax._shard import pair_mesh

    mesh = pair_mesh(PairsProblem.from_scenario(s).n_searched)
    return 1 if mesh is None else int(mesh.devices.size)


def case_plan_exp2(args, ceil) -> dict:
    return _plan_case(_scenario("experiment2", args.quick), args, straight=False)


def _row(n):
    def case(args, ceil):
        return _plan_case(row_scenario(n, quick=args.quick), args, straight=True)

    return case


CASES = {
    "pairs_exp2": case_pairs_exp2,
    "pairs_exp2_sharded": case_pairs_exp2_sharded,
    "pairs_exp1_re52": case_pairs_exp1_re52,
    "pairs_growth": case_pairs_growth,
    "pairs_chunks_row32": case_pairs_chunks_row32,
    "plan_exp2": case_plan_exp2,
    "plan_exp2_split": case_plan_exp2,  # the same, its subprocess with host devices
    "plan_row8": _row(8),
    "plan_row16": _row(16),
    "plan_row32": _row(32),
    "plan_row64": _row(64),
    "plan_scatter32": lambda args, ceil: _plan_case(scatter_scenario(32, quick=args.quick), args,
                                                    straight=False),
}


#: Cases whose subprocess sees every core as a host device (at most ``cli.CPU_DEVICES_MAX``,
#: as ``fdsjax run``): `plan()` splits its pair search over them.
HOST_DEVICE_CASES = ("pairs_exp2_sharded", "plan_exp2_split")

# --------------------------------------------------------------------------- table


def _fmt(st, unit="s", scale=1.0) -> str:
    if not isinstance(st, dict):
        return "-"
    return f"{st['median'] * scale:.3g} ({st['min'] * scale:.3g}-{st['max'] * scale:.3g}) {unit}"


def _x(r: dict, key: str) -> str:
    return f"{r[key]:.3g}x" if r.get(key) else "-"


def table(results: dict) -> str:
    """One row per case, then one per peer. ``run`` is wall seconds per call, ``CPU-s`` the
    process's CPU seconds per call and, in brackets, the cores they kept busy (CPU-s / wall).
    Every pair case gets its ratios against both peers and the floor: by wall (evaluations/s
    against scipy's, time per generation against evosax's: its cores against the peer's) and
    by CPU time (evaluations per CPU second against scipy's, CPU-s per generation against
    evosax's: the work each did, whatever its cores). A pair row's result also gives its
    thread sleeps per call (voluntary context switches: how often XLA's threads waited on one
    another, which the machine's load does not change)."""
    head = ("| case | compile | run | CPU-s (cores) | evals/s | evals/CPU-s | peak RSS / XLA | "
            "vs scipy: evals/s; per CPU-s (higher: faster) | vs evosax: time/gen; CPU-s/gen (lower: "
            "faster) | over floor "
            "| result |")
    rows = [head, "|" + "---|" * 11]
    for name, r in list(results["cases"].items()) + list((results.get("peers") or {}).items()):
        if "error" in r:
            rows.append(f"| {name} | error: {r['error']} |" + " |" * 9)
            continue
        mem = f"{r.get('peak_rss_mib', 0):.0f} MiB"
        if r.get("xla_memory_mib") is not None:
            mem += f" / {r['xla_memory_mib']:.0f} MiB"
        cpu = (f"{_fmt(r['run_cpu_s'])} ({r['cores']:.2g})" if "run_cpu_s" in r else "-")
        if name in PEER_CASES:
            comp = _fmt(r["compile_s"]) if isinstance(r.get("compile_s"), dict) else (
                f"{r['compile_s']:.3g} s" if "compile_s" in r else "-")
            if name.startswith("scipy"):
                res = (f"{r['pairs']} pair(s), one DE call each (run: per pair), scaled to all "
                       f"pairs: {r['seconds_per_generation_all_pairs'] * 1e3:.3g} ms/generation")
            else:
                res = (f"vmapped over {r['pairs']} pairs: {r['seconds_per_generation'] * 1e3:.3g} "
                       f"ms/generation, mean best {r['mean_best']:.4g}")
            rows.append(f"| {name} (peer) | {comp} | {_fmt(r['run_s'])} | {cpu} | "
                        f"{r['evals_per_s'] / 1e6:.3g} M | {r['evals_per_cpu_s'] / 1e6:.3g} M | "
                        f"{mem} | - | - | - | {res} |")
        elif name.startswith("pairs"):
            res = f"{r['feasible_pairs']}/{r['pairs']} feasible, mean best {r['mean_best']:.4g}"
            if r.get("devices", 1) > 1:
                res += f"; split over {r['devices']} host devices"
            if "voluntary_switches_per_call" in r:
                res += (f"; {r['voluntary_switches_per_call']['median']:.3g} thread sleeps "
                        "per call")
            if "same_routes_as_pairs_exp2" in r:
                res += ("; the same routes as pairs_exp2" if r["same_routes_as_pairs_exp2"]
                        else "; ROUTES DIFFER from pairs_exp2")
            if "run_over_one_chunk" in r:
                res += (f"; {r['grown']} pairs grown; {r['chunks']} chunks of "
                        f"{r['chunk_slots']}: {r['run_over_one_chunk']:.3g}x the one-chunk run "
                        f"({_fmt(r['run_one_chunk_s'])}, compile {_fmt(r['compile_one_chunk_s'])}),"
                        f" {'bit-identical' if r['equal_to_one_chunk'] else 'RESULTS DIFFER'}")
            sc = f"{_x(r, 'evals_per_s_over_scipy')}; {_x(r, 'evals_per_cpu_s_over_scipy')}"
            ev = f"{_x(r, 'time_per_gen_over_evosax')}; {_x(r, 'cpu_per_gen_over_evosax')}"
            epc = _fmt(r["evals_per_cpu_s"], "M", 1e-6) if "evals_per_cpu_s" in r else "-"
            rows.append(f"| {name} | {_fmt(r['compile_s'])} | {_fmt(r['run_s'])} | {cpu} | "
                        f"{_fmt(r['evals_per_s'], 'M', 1e-6)} | {epc} | {mem} | {sc} | {ev} | "
                        f"{_x(r, 'over_floor')} | {res} |")
        else:
            res = (f"{'feasible' if r['feasible'] else 'INFEASIBLE'}, total {r['total']:.6g}"
                   f" ({r['chosen']})")
            if r.get("straight_total") is not None:
                res += f", straight {r['straight_total']:.6g}"
            if r.get("gap_to_lower_bound") is not None:
                res += f", gap to LB {r['gap_to_lower_bound']:.4g}"
            if r.get("candidates_per_uav") is not None:
                res += (f"; pairs: {r['candidates_per_uav']} of {r['uavs']} per UAV "
                        f"({r['pairs_searched']} searched)")
            elif "pair_candidates" in r:
                res += "; all pairs"
            if r.get("devices", 1) > 1:
                res += f"; pair search split over {r['devices']} CPU devices"
            rows.append(f"| {name} | {_fmt(r['compile_s'])} | {_fmt(r['run_s'])}; warm wall "
                        f"{_fmt(r['warm_wall_s'])} | - | - | - | {mem} | - | - | - | {res} |")
    return "\n".join(rows)


def compare(results: dict) -> None:
    """Add to each pair case its ratios against the peers timed on its problem (`PEER_PROBLEM`)
    and, for a case on ``pairs_exp2``'s problem, whether its routes are ``pairs_exp2``'s bit for
    bit: evaluations per second (wall) and per CPU second (every thread of each contestant's
    process), and time per generation. Wall ratios set a case's cores against the peer's
    (each row's ``cores``); the per-CPU-second ratios compare the work each did."""
    peers = results.get("peers") or {}
    cases = results["cases"]
    one = cases.get("pairs_exp2", {})
    for name, r in cases.items():
        prob = PEER_PROBLEM.get(name)
        if prob is None or "error" in r:
            continue
        med, cpu = r["run_s"]["median"], r["run_cpu_s"]["median"]
        eps, epc = r["evals"] / med, r["evals"] / cpu
        sp, ev = peers.get(f"scipy_{prob}"), peers.get(f"evosax_{prob}")
        if sp and "error" not in sp:
            r["evals_per_s_over_scipy"] = eps / sp["evals_per_s"]
            r["evals_per_cpu_s_over_scipy"] = epc / sp["evals_per_cpu_s"]
        if ev and "error" not in ev:
            r["time_per_gen_over_evosax"] = (med / r["generations"]) / ev["seconds_per_generation"]
            r["evals_per_s_over_evosax"] = eps / ev["evals_per_s"]
            r["evals_per_cpu_s_over_evosax"] = epc / ev["evals_per_cpu_s"]
            r["cpu_per_gen_over_evosax"] = ev["evals_per_cpu_s"] / epc  # CPU-s per generation
        if name != "pairs_exp2" and prob == "exp2" and "fingerprint" in one:
            r["same_routes_as_pairs_exp2"] = r["fingerprint"] == one["fingerprint"]


#: The columns of `stage_table`, in pipeline order (`plan(timing=)`'s stages).
STAGES = ("pairs", "polish", "check_pairs", "assignment_host", "assignment", "checks")


def stage_table(results: dict) -> str:
    """Where a warm `plan()` spends its time, per stage (medians), and how it grows with N:
    the pair search and `check_pairs` grow as the N^2 pairs, the assignment's Eq. (11) as its
    N(N-1)/2 UAV pairs x instants per evaluation."""
    plans = {k: r for k, r in results["cases"].items()
             if k.startswith("plan") and "warm_stage_run_s" in r}
    if not plans:
        return ""
    cols = [c for c in STAGES if any(c in r["warm_stage_run_s"] for r in plans.values())]
    rows = ["| case | N | pairs N^2 | UAV pairs | peak RSS | " + " | ".join(cols) + " |",
            "|" + "---|" * (5 + len(cols))]
    for k, r in plans.items():
        n = r["uavs"]
        st = r["warm_stage_run_s"]
        rows.append(f"| {k} | {n} | {n * n} | {n * (n - 1) // 2} | "
                    f"{r.get('peak_rss_mib', 0):.0f} MiB | "
                    + " | ".join(f"{st[c]['median']:.3g} s" if c in st else "-" for c in cols)
                    + " |")
    return "\n".join(rows)


def _run_case(name: str, args, ceil) -> dict:
    if args.in_process:
        out = {**CASES, **PEER_CASES}[name](args, ceil)
        out["peak_rss_mib"] = _rss_mib()
        out["rss_note"] = "in-process: the high-water mark so far"
        return out
    cmd = [sys.executable, __file__, "--case", name, "--repeats", str(args.repeats),
           "--scipy-pairs", str(args.scipy_pairs), "--ceil", json.dumps(ceil)]
    cmd += ["--quick"] if args.quick else []
    cmd += [] if args.pair_candidates is None else ["--pair-candidates", args.pair_candidates]
    cmd += [] if args.peers else ["--no-peers"]
    env = None
    if name in HOST_DEVICE_CASES:
        env = dict(os.environ)
        from fdsjax.cli import CPU_DEVICES_MAX

        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count="
                            f"{min(os.cpu_count() or 1, CPU_DEVICES_MAX)}").strip()
    p = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["?"])[-1][:200]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def _pair_candidates_arg(v: str) -> str:
    if v in ("all", "auto") or (v.isdigit() and int(v) >= 1):
        return v
    raise argparse.ArgumentTypeError(f"expected all, auto or an integer >= 1, got {v!r}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny budgets (seconds), for the test")
    ap.add_argument("--repeats", type=int, default=None, help="runs per figure (default 5; 2 quick)")
    ap.add_argument("--cases", nargs="*", default=None, help=f"subset of {list(CASES)}")
    ap.add_argument("--n64", action="store_true", help="also the N = 64 row scenario")
    ap.add_argument("--pair-candidates", default=None, type=_pair_candidates_arg,
                    help="planner.pair_candidates of the plan cases: all, auto or K (default: "
                         "the scenario's, auto)")
    ap.add_argument("--no-peers", dest="peers", action="store_false", help="skip scipy/evosax")
    ap.add_argument("--scipy-pairs", type=int, default=2, help="pairs scipy is timed on")
    ap.add_argument("--in-process", action="store_true", help="no subprocess per case")
    ap.add_argument("--out", default=str(ROOT / "benchmarks"), help="folder for results.*")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--ceil", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.repeats is None:
        args.repeats = 2 if args.quick else 5
    if args.case:  # child process: one case, JSON on stdout
        out = {**CASES, **PEER_CASES}[args.case](args, json.loads(args.ceil))
        out["peak_rss_mib"] = _rss_mib()
        print(json.dumps(out))
        return out
    names = args.cases or (["pairs_exp2", "plan_exp2", "plan_row8"] if args.quick
                           else list(FULL_CASES) + (["plan_row64"] if args.n64 else []))
    t_all = time.perf_counter()
    ceil = ceilings(args.quick)
    results = {"machine": machine(), "ceilings": ceil, "quick": args.quick,
               "repeats": args.repeats, "cases": {}}
    for name in names:
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        results["cases"][name] = _run_case(name, args, ceil)
    if args.peers:  # each peer in its own process too, once per problem of the pair cases run
        results["peers"] = {}
        for prob in dict.fromkeys(PEER_PROBLEM[n] for n in names if n in PEER_PROBLEM):
            for peer in ("scipy", "evosax"):
                name = f"{peer}_{prob}"
                print(f"[bench] {name} ...", file=sys.stderr, flush=True)
                r = _run_case(name, args, ceil)
                if "skipped" not in r:
                    results["peers"][name] = r
    compare(results)
    results["wall_s"] = time.perf_counter() - t_all
    tab = table(results)
    m = results["machine"]
    header = (f"fdsjax bench ({'quick' if args.quick else 'full'}, {args.repeats} runs per "
              f"figure, median (min-max)) on {m['cpu']}, {m['cores']} cores, {m['backend']} "
              f"({m['device']}), jax {m['jax']}, load average {m['load_average']}; ceilings "
              f"{ceil['flops_per_s'] / 1e9:.3g} GFLOP/s ({ceil.get('matmul_cores', 0):.2g} "
              f"cores), {ceil['bytes_per_s'] / 1e9:.3g} GB/s ({ceil.get('update_cores', 0):.2g} "
              f"cores); "
              f"wall {results['wall_s']:.0f} s")
    stab = stage_table(results)
    if stab:
        tab += ("\n\nWarm `plan()` by stage (run seconds, medians; `plan(timing=)`'s "
                "`stages`):\n\n" + stab)
    print(header)
    print(tab)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(f"# Benchmark results\n\n{header}\n\n{tab}\n")
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    return results


if __name__ == "__main__":
    main()
