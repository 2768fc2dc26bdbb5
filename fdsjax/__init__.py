"""fdsjax: multi-UAV cooperative 3D trajectory planning with FDS-ADEA, in JAX.

The public API; every name is re-exported from a private module (see ARCHITECTURE.md).
"""

import importlib.metadata as _metadata

from ._assign import (
    AssignProblem as AssignProblem,
    AssignResult as AssignResult,
    assignment_seed as assignment_seed,
    evaluate_assignment as evaluate_assignment,
    exact_assignment as exact_assignment,
    improve_assignment as improve_assignment,
    solve_assignment as solve_assignment,
)
from ._coding import (
    codes_from_permutation as codes_from_permutation,
    correct_permutation as correct_permutation,
)
from ._de import (
    ADEA as ADEA,
    DE as DE,
    MOGA as MOGA,
    MSFDE as MSFDE,
    AbstractSolver as AbstractSolver,
    Problem as Problem,
    Solution as Solution,
    solve as solve,
)
from ._de.select import make_solver as make_solver
from ._domain import PairDomain as PairDomain, make_domain as make_domain
from ._contract import load_plan as load_plan
from ._export import write_outputs as write_outputs
from ._outdir import atomic_output_dir as atomic_output_dir
from ._pairs import (
    PairsProblem as PairsProblem,
    PairsSolution as PairsSolution,
    check_pairs as check_pairs,
    solve_pairs as solve_pairs,
)
from ._path_cost import PathReport as PathReport, PathWeights as PathWeights
from ._polish import PolishInfo as PolishInfo, polish as polish, polish_cost as polish_cost
from ._plan import Plan as Plan, plan as plan, plan_document as plan_document
from ._defaults import derived_defaults as derived_defaults
from ._scenario import (
    Airspace as Airspace,
    NoFly as NoFly,
    PlannerSettings as PlannerSettings,
    Radar as Radar,
    Scenario as Scenario,
    ScenarioError as ScenarioError,
    Target as Target,
    TerrainSpec as TerrainSpec,
    UAV as UAV,
    Weights as Weights,
    load_scenario as load_scenario,
)
from ._shard import (
    device_mesh as device_mesh,
    pair_mesh as pair_mesh,
    shard_pairs_problem as shard_pairs_problem,
    solve_pairs_seeds as solve_pairs_seeds,
    solve_pairs_sharded as solve_pairs_sharded,
    split_search as split_search,
)
from ._spline import bspline_eval as bspline_eval, bspline_matrix as bspline_matrix
from ._bound import TerrainBound as TerrainBound
from ._terrain import GeoRef as GeoRef, Terrain as Terrain, TerrainError as TerrainError
from ._threats import Threats as Threats
from ._verify import verify_plan as verify_plan

try:
    __version__ = _metadata.version("fdsjax")
except _metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.1.0"
