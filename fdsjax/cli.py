"""The ``fdsjax`` console script.

Exit codes: 0 success (a feasible plan); 2 bad input (every problem printed, nothing
written); 3 a plan was made but violates some constraint.
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources
from pathlib import Path

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_INFEASIBLE = 3


def default_config() -> Path:
    """The built-in default scenario shipped inside the package (same as configs/demo.toml)."""
    return Path(str(resources.files("fdsjax") / "data" / "demo.toml"))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fdsjax",
        description="Multi-UAV cooperative 3D trajectory planning with FDS-ADEA, in JAX.",
    )
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    sc = sub.add_parser(
        "scenario",
        help="validate a scenario file and draw it (3D view and top view)",
        description="Validate CONFIG (default: the built-in scenario) and write "
        "scenario_3d.png and scenario_top.png into DIR.",
    )
    sc.add_argument("config", nargs="?", help="scenario TOML file (default: built-in demo)")
    sc.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    sc.add_argument("--force", action="store_true", help="replace a non-empty output folder")

    rn = sub.add_parser(
        "run",
        help="plan a scenario: paths for every pair, assignment, checks, outputs",
        description="Plan CONFIG (default: the built-in scenario) and write plan.json, "
        "trajectories.csv, terrain.tif, figures and one QGC WPL mission per UAV into DIR. "
        "Exit 0: feasible plan; 2: bad input; 3: a plan that violates some constraint.",
    )
    rn.add_argument("config", nargs="?", help="scenario TOML file (default: built-in demo)")
    rn.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    rn.add_argument("--seed", type=int, default=None, help="PRNG seed (default: planner.seed)")
    rn.add_argument("--force", action="store_true", help="replace a non-empty output folder")
    rn.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    rn.add_argument("--quiet", action="store_true", help="no progress lines")
    rn.add_argument(
        "--polish",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="gradient polish of every pair route after the DE (default: planner.gradient_polish)",
    )
    rn.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        metavar="N",
        help="CPU devices the pair search is split over (also: FDSJAX_CPU_DEVICES; default: one "
        "per usable core, at most 4; 1: no split; no effect when XLA_FLAGS sets "
        "--xla_force_host_platform_device_count). Each device searches its share of the pairs "
        "with no collective between them; the routes are the same as on one device",
    )
    rn.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the persistent compilation cache (also: FDSJAX_NO_CACHE=1); by "
        "default compiled stages are kept in $XDG_CACHE_HOME/fdsjax/jax (~/.cache/fdsjax/jax) "
        "so a second run of a scenario with the same shapes skips most compilation",
    )

    vf = sub.add_parser(
        "verify",
        help="re-check a written plan against its terrain.tif and threats",
        description="Independently re-check DIR/plan.json against DIR/terrain.tif. Exit 0 when "
        "nothing is violated, 3 when something is (each violation printed; those the plan did "
        "not report are marked), 2 when DIR is not a readable plan.",
    )
    vf.add_argument("dir", help="a folder written by 'fdsjax run' (or any tool following the schema)")
    return p


def main(argv: list[str] | None = None) -> int:
    """The console script. Called with ``argv`` (in-process, e.g. from tests), ``run`` leaves
    the JAX CPU device count alone unless ``--cpu-devices`` is given."""
    args = _parser().parse_args(argv)
    args.script = argv is None
    if args.version:
        from . import __version__

        print(f"fdsjax {__version__}")
        return EXIT_OK
    if args.command is None:
        _parser().print_help()
        return EXIT_BAD_INPUT
    if args.command == "scenario":
        return _cmd_scenario(args)
    if args.command == "run":
        return _cmd_run(args)
    if args.command == "verify":
        return _cmd_verify(args)
    raise AssertionError(args.command)  # pragma: no cover


def _err(msg: str) -> None:
    print(f"fdsjax: error: {msg}", file=sys.stderr)


def _load_for_output(args):
    """Check ``--out`` first (before any work), then load the scenario.

    Returns the scenario, or None after printing the problem (the caller exits 2).
    """
    from ._outdir import OutputDirError, check_output_dir
    from ._scenario import ScenarioError, load_scenario

    try:
        check_output_dir(args.out, force=args.force)
    except OutputDirError as e:
        _err(str(e))
        return None
    try:
        scen = load_scenario(Path(args.config) if args.config else default_config())
    except ScenarioError as e:
        _err(str(e))
        return None
    for w in scen.warnings:
        print(f"fdsjax: warning: {w}", file=sys.stderr)
    if scen.planner.derived:
        print(f"fdsjax: {derived_line(scen)}", file=sys.stderr)
    return scen


def derived_line(scen) -> str:
    """One line naming the planner settings derived from the scenario, with their values."""

    def fmt(v):
        if isinstance(v, tuple):
            return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    p = scen.planner
    vals = "; ".join(f"planner.{n} = {fmt(getattr(p, n))}" for n in p.derived)
    return f"derived from the scenario ({scen.unit}): {vals}"


def _cmd_scenario(args) -> int:
    from . import plot
    from ._outdir import atomic_output_dir

    scen = _load_for_output(args)
    if scen is None:
        return EXIT_BAD_INPUT

    with atomic_output_dir(args.out, force=args.force) as tmp:
        paths = plot.save_scenario_figures(scen, tmp)
    xmin, xmax, ymin, ymax = scen.terrain.extent
    print(f"scenario '{scen.name}' is valid ({scen.source})")
    print(
        f"  {scen.n_uavs} UAVs, {scen.n_targets} mission points, {len(scen.radars)} radars, "
        f"{len(scen.nofly)} no-fly zones, {len(scen.order)} order constraints"
    )
    z = scen.terrain.z
    print(
        f"  terrain {scen.terrain_spec.source}: x [{xmin:g}, {xmax:g}], y [{ymin:g}, {ymax:g}] "
        f"{scen.unit}, height {float(z.min()):.4g}..{float(z.max()):.4g} {scen.unit}, "
        f"grid {z.shape[1]} x {z.shape[0]}"
    )
    for p in paths:
        print(f"  wrote {Path(args.out) / p.name}")
    return EXIT_OK


#: `fdsjax run` makes one CPU device per usable core, at most this many (`_cpu_devices`).
CPU_DEVICES_MAX = 4


def _cpu_devices(requested: int | None) -> int | None:
    """Make the CPU backend ``requested`` devices (default ``FDSJAX_CPU_DEVICES``, else one per
    usable core, at most `CPU_DEVICES_MAX`), before JAX starts it, so `plan()` splits the pair
    search over them (`fdsjax.split_search`). Returns the count set, or None where the user's
    XLA_FLAGS or JAX configuration already chose one (or the CPU backend already started).
    Raises ValueError for a count below 1.

    The split is on by default since round 14: each device searches its share of the pairs
    and nothing passes between devices inside a program (no XLA collective: the host chooses
    the pairs domain growth re-searches between two calls), so a busy machine can slow it but
    not deadlock it. Until round 13 the split was one GSPMD program whose all-reduces and
    all-gathers ran as XLA CPU collectives, and on a busy machine XLA aborted the process after
    its 40 s rendezvous timeout (3 of 11 two-device runs on a 2-core machine at load 5-7,
    round 9), so it was opt-in. Only 2 devices on 2 cores were measured; the cap of 4 is a
    guess that more help on more cores."""
    import os

    if requested is None:
        env = os.environ.get("FDSJAX_CPU_DEVICES", "").strip()
        if env:
            try:
                requested = int(env)
            except ValueError:
                raise ValueError(f"FDSJAX_CPU_DEVICES: must be an integer, got {env!r}") from None
    if requested is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):  # not Linux
            cores = os.cpu_count() or 1
        requested = max(1, min(cores, CPU_DEVICES_MAX))
    if requested < 1:
        raise ValueError(f"must be >= 1, got {requested}")
    import jax

    if ("xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
            or jax.config.jax_num_cpu_devices != -1):
        return None
    try:
        jax.config.update("jax_num_cpu_devices", requested)
    except RuntimeError:  # the CPU backend already started (fdsjax called in-process)
        return None
    return requested


def _cmd_run(args) -> int:
    import dataclasses
    import time

    from ._outdir import atomic_output_dir

    if args.seed is not None and args.seed < 0:
        _err(f"--seed: must be >= 0, got {args.seed}")
        return EXIT_BAD_INPUT
    try:
        if args.script or args.cpu_devices is not None:
            _cpu_devices(args.cpu_devices)
    except ValueError as e:
        _err(f"--cpu-devices: {e}")
        return EXIT_BAD_INPUT
    from ._cache import enable_compile_cache

    # On before the scenario is read: its checks run small JAX programs, cached too.
    cache = None if args.no_cache else enable_compile_cache()
    scen = _load_for_output(args)
    if scen is None:
        return EXIT_BAD_INPUT
    if args.seed is not None:
        scen = scen.replace(planner=dataclasses.replace(scen.planner, seed=args.seed))

    from ._export import write_outputs
    from ._plan import plan, plan_document

    say = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    if say:
        say(f"fdsjax: planning '{scen.name}' ({scen.source}), seed {scen.planner.seed}")
        say("fdsjax: compilation cache " + (f"in {cache}" if cache else "off"))
    t0 = time.perf_counter()
    timing: dict = {}
    result = plan(scen, progress=say, timing=timing, polish=args.polish)
    doc = plan_document(result, scen, timing=timing)
    from ._routecheck import off_grid_warnings

    # Routes past the terrain grid's edge were judged over the edge's heights (clamped).
    for w in off_grid_warnings(result.trajectory, scen.terrain, scen.unit, result.perm):
        print(f"fdsjax: warning: {w}", file=sys.stderr)
    with atomic_output_dir(args.out, force=args.force) as tmp:
        write_outputs(doc, scen, tmp, figures=not args.no_figures)
    wall = time.perf_counter() - t0
    _summary(doc, args.out, wall)
    return EXIT_OK if doc["feasible"] else EXIT_INFEASIBLE


def _summary(doc: dict, out, wall: float) -> None:
    o = doc["objective"]
    unit = doc["units"]["length"]
    print(f"plan '{doc['scenario']['name']}': {'FEASIBLE' if doc['feasible'] else 'INFEASIBLE'}")
    print("  assignment (UAV -> mission point): "
          + ", ".join(f"{i}->{j}" for i, j in enumerate(doc["assignment"])))
    print(f"  objective {o['total']:.6g} = distance {o['distance']:.6g} {unit}, "
          f"time {o['time']:.4g} h, penalty {o['penalty']:.6g}")
    if o["exact_optimum"] is not None:
        print("  " + _exact_line(o["total"], o["exact_optimum"]))
    sep = doc["min_separation"]
    print(f"  smallest separation {'n/a' if sep is None else f'{sep:.4g} {unit}'}")
    for r in doc["routes"]:
        print(f"  UAV {r['uav']} -> {r['target']}: {r['length']:.4g} {unit} at {r['speed']:.4g} "
              f"{unit}/h after {r['wait_h']:.3g} h wait; clearance {r['min_terrain_clearance']:.3g}, "
              f"largest turn {r['max_heading_change_deg']:.3g} deg")
    for v in doc["violations"]:
        print(f"  VIOLATION {v['constraint']}: uav {v['uav']}, target {v['target']}: "
              f"value {v['value']:.6g}, limit {v['limit']:.6g}"
              + (f" ({v['reason']})" if v.get("reason") else ""))
    from ._export import infeasible_reasons

    for why in infeasible_reasons(doc):  # where the pairs alone show no plan can be feasible
        print(f"  why: {why}")
    t = doc["timing"]
    print(f"  time: compile {t['compile_s']:.1f} s, run {t['run_s']:.2f} s, wall {wall:.1f} s")
    print(f"  wrote {out}/")


def _exact_line(total: float, exact: float) -> str:
    """The summary's line on the enumerated optimum. The enumeration scores assignments with
    the search's speeds and waits; a plan re-timed after its checks (`fdsjax._deconflict`,
    where separation conflicts remained) can come out below it, and then says so instead of
    printing a negative gap."""
    gap = total - exact
    if gap >= -1e-6 * max(abs(exact), 1.0):
        return f"exact optimum {exact:.6g} (the plan's gap to it {gap:.3g})"
    return (f"exact optimum {exact:.6g} under the search's speeds and waits; the plan, re-timed "
            f"after its checks, is {-gap:.3g} below it")


def _cmd_verify(args) -> int:
    from ._contract import PlanError, load_plan
    from ._verify import compare_with_reported, verify_plan

    try:
        doc = load_plan(Path(args.dir) / "plan.json")
        notes: list[str] = []
        found = verify_plan(args.dir, notes=notes)
    except (PlanError, ValueError, OSError) as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    unreported = compare_with_reported(found, doc.get("violations", []))
    unrep_ids = {id(v) for v in unreported}
    for v in found:
        mark = "  (NOT REPORTED by the plan)" if id(v) in unrep_ids else ""
        what = "REPORT MISMATCH" if v.get("kind") == "report" else "VIOLATION"
        print(f"{what} {v['constraint']}: uav {v['uav']}, target {v['target']}: "
              f"value {v['value']:.6g}, limit {v['limit']:.6g}{mark}")
        if v.get("detail"):
            print(f"    {v['detail']}")
    for n in notes:
        print(f"note: {n}")
    print(f"verify {args.dir}: {len(found)} violation(s), {len(unreported)} not reported by the plan")
    return EXIT_OK if not found else EXIT_INFEASIBLE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
