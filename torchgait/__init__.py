"""torchgait: batched, differentiable prediction of 3D human walking by optimization.

The formulation is Kim et al. 2008 (J. Biomech. Eng. 130, doi:10.1115/1.2898730):
a 31-DOF human whose joint histories are modified cubic B-splines with optimized
knot spacing, balanced by keeping the ZMP inside the base of support. Many gait
variants are solved at once as a batch.
"""

__version__ = "0.1.0"

from .api import Solution, build_problem, solve, solve_variants  # noqa: E402
from .config import load_config  # noqa: E402
from .export.usd import export_usd  # noqa: E402
from .model import Anthropometry, load_skeleton, scale_skeleton  # noqa: E402

__all__ = ["Anthropometry", "Solution", "build_problem", "export_usd", "load_config",
           "load_skeleton", "scale_skeleton", "solve", "solve_variants", "__version__"]
