"""Figures: the scenario (and planned routes) in 3D over the terrain, a top view, convergence.

matplotlib is imported lazily (Agg backend), so importing fdsjax never needs a display.
Every function takes optional ``routes``: a list of ``(uav_index, target_index, xyz[S, 3])``
flown trajectories to draw over the scenario.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = [
    "convergence",
    "save_tight",
    "save_plan_figures",
    "save_scenario_figures",
    "scenario_3d",
    "scenario_top",
]


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "cairo"):
        try:
            matplotlib.use("Agg")
        except Exception:  # pragma: no cover - a backend already in use stays
            pass
    import matplotlib.pyplot as plt

    return plt


def save_tight(fig, path, dpi: int = 110) -> None:
    """``fig.savefig(path, bbox_inches="tight")`` in one draw instead of two.

    matplotlib's ``bbox_inches="tight"`` renders the whole figure once to measure it and again
    to write it; the bounding box of the artists needs only their extents, so it is measured
    here first (same crop, same padding) and passed in. On the 3D views (a 120 x 120 surface)
    this takes about 0.3 s off each figure.
    """
    import matplotlib as mpl

    pad = mpl.rcParams["savefig.pad_inches"]
    box = fig.get_tightbbox(fig.canvas.get_renderer()).padded(pad)
    fig.savefig(path, dpi=dpi, bbox_inches=box)


def _grid(terrain, max_cells: int = 120):
    xs = np.asarray(terrain.xs())
    ys = np.asarray(terrain.ys())
    z = np.asarray(terrain.z, dtype=np.float64)
    sy = max(1, int(np.ceil(len(ys) / max_cells)))
    sx = max(1, int(np.ceil(len(xs) / max_cells)))
    return xs[::sx], ys[::sy], z[::sy, ::sx]


def _colors(n: int):
    plt = _plt()
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def scenario_3d(scenario, routes: Sequence | None = None, *, ax=None, title: str | None = None):
    """3D view: terrain surface, radar hemispheres, no-fly cylinders, UAVs, mission points."""
    plt = _plt()
    if ax is None:
        fig = plt.figure(figsize=(10, 7.5))
        # Draw in zorder (routes over the terrain), not matplotlib's depth guess, which
        # hides whole lines under the surface.
        ax = fig.add_subplot(projection="3d", computed_zorder=False)
        ax.view_init(elev=38, azim=-62)
    xs, ys, z = _grid(scenario.terrain)
    X, Y = np.meshgrid(xs, ys)
    ax.plot_surface(X, Y, z, cmap="terrain", linewidth=0, antialiased=False, alpha=0.75,
                    rstride=1, cstride=1, zorder=1)
    u = np.linspace(0, 2 * np.pi, 32)
    for r in scenario.radars:
        v = np.linspace(0, np.pi / 2, 12)
        cx, cy, cz = r.center
        ax.plot_surface(
            cx + r.radius * np.outer(np.cos(u), np.sin(v)),
            cy + r.radius * np.outer(np.sin(u), np.sin(v)),
            cz + r.radius * np.outer(np.ones_like(u), np.cos(v)),
            color="tab:red", alpha=0.18, linewidth=0, zorder=2,
        )
    for zone in scenario.nofly:
        h = np.linspace(0, zone.height, 8)
        U, H = np.meshgrid(u, h)
        ax.plot_surface(zone.center[0] + zone.radius * np.cos(U),
                        zone.center[1] + zone.radius * np.sin(U), H,
                        color="tab:purple", alpha=0.3, linewidth=0, zorder=3)
    _points_and_routes(ax, scenario, routes, three_d=True)
    xmin, xmax, ymin, ymax = scenario.terrain.extent
    ax.set_box_aspect((xmax - xmin, ymax - ymin, 0.45 * max(xmax - xmin, ymax - ymin)))
    ax.set_xlabel(f"x ({scenario.unit})")
    ax.set_ylabel(f"y ({scenario.unit})")
    ax.set_zlabel(f"z ({scenario.unit})")
    ax.set_title(title or f"{scenario.name}: 3D view")
    return ax


def scenario_top(scenario, routes: Sequence | None = None, *, ax=None, title: str | None = None):
    """Top view: terrain contours, threat footprints, UAVs, mission points, routes."""
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(8, 8))
    xs, ys, z = _grid(scenario.terrain, max_cells=300)
    cs = ax.contourf(xs, ys, z, levels=20, cmap="terrain", alpha=0.85)
    plt.colorbar(cs, ax=ax, shrink=0.8, label=f"terrain height ({scenario.unit})")
    for i, r in enumerate(scenario.radars):
        ax.add_patch(plt.Circle(r.center[:2], r.radius, color="tab:red", alpha=0.25,
                                label="radar" if i == 0 else None))
    for i, zone in enumerate(scenario.nofly):
        ax.add_patch(plt.Circle(zone.center, zone.radius, color="tab:purple", alpha=0.35,
                                hatch="//", label="no-fly zone" if i == 0 else None))
    _points_and_routes(ax, scenario, routes, three_d=False)
    ax.set_aspect("equal")
    xmin, xmax, ymin, ymax = scenario.terrain.extent
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_xlabel(f"x ({scenario.unit})")
    ax.set_ylabel(f"y ({scenario.unit})")
    ax.set_title(title or f"{scenario.name}: top view")
    ax.legend(loc="upper left", fontsize=8)
    return ax


def _points_and_routes(ax, scenario, routes, *, three_d: bool):
    starts = scenario.starts()
    tgts = scenario.target_positions()
    cols = _colors(max(len(starts), 1))
    dims = 3 if three_d else 2
    for i, p in enumerate(starts):
        ax.scatter(*p[:dims], color=cols[i], marker="o", s=50, edgecolor="k",
                   label="UAV start" if i == 0 else None, zorder=11)
        if not three_d:
            ax.annotate(f"U{i}", p[:2], textcoords="offset points", xytext=(4, 4), fontsize=8)
    for j, p in enumerate(tgts):
        ax.scatter(*p[:dims], color="gold", marker="*", s=140, edgecolor="k",
                   label="mission point" if j == 0 else None, zorder=11)
        if not three_d:
            ax.annotate(f"T{j}", p[:2], textcoords="offset points", xytext=(4, -10), fontsize=8)
    for i, j, xyz in routes or ():
        xyz = np.asarray(xyz)
        ax.plot(*xyz[:, :dims].T, color=cols[i % len(cols)], lw=2.2, zorder=10)


def convergence(histories: dict[str, np.ndarray], *, ax=None, title: str = "convergence",
                ylabel: str = "best cost"):
    """Best-so-far curves, one per label (e.g. one per UAV–mission pair or per algorithm)."""
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(8, 5))
    for label, h in histories.items():
        h = np.asarray(h)
        ax.plot(np.arange(1, len(h) + 1), h, label=label)
    ax.set_xlabel("generation")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if len(histories) <= 12:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return ax


def save_scenario_figures(scenario, out_dir: str | Path, routes: Sequence | None = None,
                          *, prefix: str = "scenario") -> list[Path]:
    """Write ``<prefix>_3d.png`` and ``<prefix>_top.png`` into `out_dir`; returns the paths."""
    plt = _plt()
    out_dir = Path(out_dir)
    paths = []
    for name, fn in (("3d", scenario_3d), ("top", scenario_top)):
        ax = fn(scenario, routes)
        fig = ax.figure
        p = out_dir / f"{prefix}_{name}.png"
        save_tight(fig, p)
        plt.close(fig)
        paths.append(p)
    return paths


def save_plan_figures(doc: dict, scenario, out_dir: str | Path) -> list[Path]:
    """A plan document's figures: ``plan_3d.png``, ``plan_top.png`` and ``convergence.png``.

    The team's routes (``doc["routes"]``) over the scenario, 3D and top view, and the two
    convergence curves (pair planning, assignment), one panel each.
    """
    out = Path(out_dir)
    routes = [
        (r["uav"], r["target"], np.asarray(r["trajectory"], dtype=np.float64))
        for r in doc["routes"]
    ]
    paths = save_scenario_figures(scenario, out, routes=routes, prefix="plan")
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    curves = (
        ("pairs", "pair planning (ADEA, all UAV–mission-point pairs)", "sum of best path costs"),
        ("assignment", "assignment (permutation DE, Eq. 11)", "best objective"),
    )
    for ax, (key, title, ylabel) in zip(axes, curves):
        h = np.asarray(doc["convergence"][key], dtype=np.float64)
        if h.size:
            convergence({key: h}, ax=ax, title=title, ylabel=ylabel)
            # Penalties (1000 per violation) make early values decades above the final one.
            if np.all(h > 0) and h.max() > 100 * h.min():
                ax.set_yscale("log")
        else:
            ax.set_title(title)
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    p = out / "convergence.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return paths + [p]
