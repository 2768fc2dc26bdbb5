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
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.version:
        from . import __version__

        print(f"fdsjax {__version__}")
        return EXIT_OK
    if args.command is None:
        _parser().print_help()
        return EXIT_BAD_INPUT
    if args.command == "scenario":
        return _cmd_scenario(args)
    raise AssertionError(args.command)  # pragma: no cover


def _err(msg: str) -> None:
    print(f"fdsjax: error: {msg}", file=sys.stderr)


def _load(config: str | None):
    from ._scenario import ScenarioError, load_scenario

    path = Path(config) if config else default_config()
    try:
        return load_scenario(path), None
    except ScenarioError as e:
        return None, str(e)


def _cmd_scenario(args) -> int:
    from ._outdir import OutputDirError, atomic_output_dir, check_output_dir

    try:
        check_output_dir(args.out, force=args.force)
    except OutputDirError as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    scen, problem = _load(args.config)
    if scen is None:
        _err(problem)
        return EXIT_BAD_INPUT
    from . import plot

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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
