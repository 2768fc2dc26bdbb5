"""Helpers shared by the experiment scripts: timing, machine note, results.md / results.json."""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

import fdsjax

ROOT = Path(__file__).resolve().parents[1]


def source_commit() -> str:
    """The git commit of the code that produced the results ("+dirty" with local changes;
    "unknown" outside a git checkout)."""
    import subprocess

    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                "fdsjax", "experiments", "configs"], cwd=ROOT, check=True,
                               capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def machine() -> dict:
    """Where the numbers were taken (the shared 2-core machine, as a dict for results.json),
    and from which commit."""
    return dict(commit=source_commit(),
        platform=platform.platform(), machine=platform.machine(), cores=os.cpu_count(),
        backend=jax.default_backend(), jax=jax.__version__, fdsjax=fdsjax.__version__,
        date_utc=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
        load_avg_1min=os.getloadavg()[0],
    )


def machine_line(m: dict) -> str:
    load = m["load_avg_1min"]
    busy = (f"the machine was shared with other jobs (1-min load average {load:.1f} at the "
            "start), so times are noisy: ratios in the same run are more telling than absolute "
            "seconds" if load > 1.5 else
            f"the machine was otherwise idle (1-min load average {load:.1f} at the start)")
    return (f"Times: {m['cores']} CPU cores ({m['machine']}, jax {m['jax']} on {m['backend']}), "
            f"{m['date_utc']} UTC, code at commit {m.get('commit', 'unknown')}; {busy}. The "
            "paper's times are MATLAB R2016a on its machine.")


def compile_aot(fn, *args, **kwargs):
    """Ahead-of-time compile ``fn`` (an ``eqx.filter_jit`` function): (compiled, seconds)."""
    t0 = time.perf_counter()
    c = fn.lower(*args, **kwargs).compile()
    return c, time.perf_counter() - t0


def timed(fn, *args, **kwargs):
    """Call ``fn`` and wait for every array: (result, seconds)."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    jax.block_until_ready(out)
    return out, time.perf_counter() - t0


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return _plain(np.asarray(x).tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None  # JSON has no inf/NaN: null
    return x


def write_results(out: Path, markdown: str, data: dict) -> None:
    """Write ``results.md`` and ``results.json`` into ``out`` (created)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(markdown)
    (out / "results.json").write_text(json.dumps(_plain(data), separators=(",", ":")) + "\n")


def finish(out: Path, md: list[str], data: dict, figures=None) -> None:
    """Close ``md`` with the machine note (``data["machine"]``) and the line
    ``figures(out)`` returns (it draws into ``out``, created first), write results.md and
    results.json, and print results.md."""
    md = md + [machine_line(data["machine"]), ""]
    out.mkdir(parents=True, exist_ok=True)
    if figures is not None:
        md.append(figures(out))
    write_results(out, "\n".join(md) + "\n", data)
    print("\n".join(md))


def md_table(header: list[str], rows: list[list]) -> str:
    def cell(v):
        if isinstance(v, float):
            return f"{v:.2f}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def savefig(fig, path: Path) -> str:
    import matplotlib.pyplot as plt

    from fdsjax.plot import save_tight

    save_tight(fig, path)
    plt.close(fig)
    return path.name


# Table 5 of the paper: UAV i (1-based) strikes mission point PAPER_SOLT[i - 1].
PAPER_SOLT = (1, 3, 4, 2, 5, 7, 8, 6)


def table5_routes(scenario):
    """(uav index [8], mission-point index [8]), 0-based, of Table 5's assignment."""
    uav = np.arange(len(PAPER_SOLT))
    return uav, np.asarray(PAPER_SOLT) - 1


def route_solver(base, solver, generations: int):
    """``run(start [3], target [3], vmax, pa [3], key) -> dict`` planning ONE route with
    `fdsjax.solve_pairs` on a 1 x 1 copy of ``base`` (a `PairsProblem`); vmap it over routes,
    seeds and Pa."""
    import equinox as eqx

    def run(start, target, vmax, pa, key):
        prob = eqx.tree_at(lambda p: (p.starts, p.targets, p.vmax, p.pa), base,
                           (start[None], target[None], vmax[None], pa))
        sol = fdsjax.solve_pairs(prob, solver, key=key, generations=generations)
        return dict(cost=sol.fitness[0, 0], feasible=sol.feasible[0, 0], length=sol.length[0, 0],
                    history=sol.history[0, 0], trajectory=sol.trajectory[0, 0],
                    key_points=sol.key_points[0, 0])

    return run


def routes_call(base, solver, generations: int, uav, tgt):
    """A jitted ``f(pas [P, 3], keys [S]) -> dict of [P, S, R, ...]``: the routes ``uav[r] ->
    tgt[r]`` for every Pa and seed in ONE compiled call (route r uses fold_in(key, r))."""
    import equinox as eqx
    import jax.random as jr

    one = route_solver(base, solver, generations)
    starts, targets, vmax = base.starts[uav], base.targets[tgt], base.vmax[uav]
    r = np.arange(len(uav))

    def per_seed(pa, key):
        keys = jax.vmap(lambda i: jr.fold_in(key, i))(r)
        return jax.vmap(one, (0, 0, 0, None, 0))(starts, targets, vmax, pa, keys)

    return eqx.filter_jit(jax.vmap(jax.vmap(per_seed, (None, 0)), (0, None)))


#: --quick: the smallest sizes that still run every code path (compile time dominates).
QUICK = dict(population=10, generations=5, key_points=2, candidates=2, samples=8)


def quick_scenario(s):
    """``s`` with the planner shrunk to :data:`QUICK`."""
    import dataclasses

    return dataclasses.replace(s, planner=dataclasses.replace(s.planner, **QUICK))


def start(doc: str, name: str, argv=None, *, seeds: int | None = None, quick_seeds: int = 2,
          config: str | None = None):
    """Parse the common options (--quick, --out, and --seeds when ``seeds`` is given) and load
    ``configs/<config or name>.toml``; --quick shrinks the planner to population 10, 5
    generations (:data:`QUICK`). Returns (args, out folder, scenario)."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (the test's smoke run)")
    ap.add_argument("--out", default=None)
    if seeds is not None:
        ap.add_argument("--seeds", type=int, default=seeds)
    args = ap.parse_args(argv)
    out = Path(args.out or ROOT / "results" / (f"{name}-quick" if args.quick else name))
    s = fdsjax.load_scenario(ROOT / "configs" / f"{config or name}.toml")
    if args.quick:
        s = quick_scenario(s)
        if seeds is not None:
            args.seeds = quick_seeds
    return args, out, s
