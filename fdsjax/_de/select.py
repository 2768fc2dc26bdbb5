"""The pair solver a scenario's ``[planner]`` names (``planner.algorithm``), Table 8's
parameters wired through.

=============  ==========================================  ============================
algorithm      solver                                      ``planner.F`` / ``planner.CR``
=============  ==========================================  ============================
``"adea"``     :class:`~fdsjax._de.adaptive.ADEA`           unused: Table 1's per-strategy
                                                           F and CR
``"de"``       :class:`~fdsjax._de.classic.DE`, rand/1/bin  F and CR (Table 2's P_c, S_c)
``"msfde"``    :class:`~fdsjax._de.msfde.MSFDE`             F's mean and CR's initial mean
                                                           (Table 8: 0.8, 0.25)
``"moga"``     :class:`~fdsjax._de.ga.MOGA`                 mutation and crossover rates
                                                           (Table 8: 0.3, 0.7)
=============  ==========================================  ============================

FS-ADEA is ``"adea"`` with ``planner.domain = "full"`` (a property of the search space, not of
the solver).
"""

from __future__ import annotations

from .adaptive import ADEA
from .base import AbstractSolver
from .classic import DE
from .ga import MOGA
from .msfde import MSFDE

__all__ = ["SOLVERS", "make_solver", "solver_from_planner"]

SOLVERS = ("adea", "de", "msfde", "moga")


def make_solver(
    algorithm: str, *, population: int, groups: int = 5, F: float = 0.4, CR: float = 0.5
) -> AbstractSolver:
    """The solver of ``planner.algorithm`` with the planner's population, groups, F and CR."""
    if algorithm == "adea":
        return ADEA(population=population, groups=groups)
    if algorithm == "de":
        return DE("rand1", population=population, F=F, CR=CR)
    if algorithm == "msfde":
        return MSFDE(population=population, F_mean=F, CR_init=CR)
    if algorithm == "moga":
        return MOGA(population=population, mutation=F, crossover=CR)
    raise ValueError(f"planner.algorithm: must be one of {list(SOLVERS)}, got {algorithm!r}")


def solver_from_planner(planner) -> AbstractSolver:
    """:func:`make_solver` from a `PlannerSettings`."""
    return make_solver(planner.algorithm, population=planner.population, groups=planner.groups,
                       F=planner.F, CR=planner.CR)
