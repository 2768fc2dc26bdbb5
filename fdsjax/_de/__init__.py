"""The differential-evolution solver family: generic box-constrained minimisers.

``solve(solver, problem, *, key, generations)`` runs any :class:`AbstractSolver` (``ADEA``,
``DE``, ``MSFDE``, ``MOGA``) on a :class:`Problem` in one jit-compiled ``lax.scan``.
"""

from .adaptive import ADEA as ADEA
from .base import AbstractSolver as AbstractSolver
from .base import Info as Info
from .base import Problem as Problem
from .base import Solution as Solution
from .base import State as State
from .base import evaluate as evaluate
from .base import solve as solve
from .classic import DE as DE
from .ga import MOGA as MOGA
from .msfde import MSFDE as MSFDE
