"""fdsjax: multi-UAV cooperative 3D trajectory planning with FDS-ADEA, in JAX.

The public API; every name is re-exported from a private module (see ARCHITECTURE.md).
"""

from importlib.metadata import PackageNotFoundError, version as _version

from ._scenario import (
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

try:
    __version__ = _version("fdsjax")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.1.0"
