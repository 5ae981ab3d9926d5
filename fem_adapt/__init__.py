"""fem-adapt: optimal conforming anisotropic all-quad refinement for adaptive FE.

Pipeline, one pure function per stage::

    problem = formulate(mesh, split=S, c=1.0)       # fem_adapt.formulation
    solution = solve(problem, "auto")               # fem_adapt.solve
    refined = apply_refinement(mesh, solution)      # fem_adapt.templates
    report = validate_refinement(refined, ...)      # fem_adapt.validate
"""

from .errors import (
    EstimatorWarning,
    FemAdaptError,
    InfeasibleRefinementError,
    InvalidMeshError,
    InvalidProblemError,
    MeshReadError,
    MissingRegionsWarning,
    SolverError,
)
from .formulation import RefinementProblem, evaluate, formulate, region_costs
from .naive import naive_solution
from .solution import RefinementSolution
from .solve import solve
from .templates import MeshHistory, RefinedMesh, apply_refinement
from .topology import QuadTopology, check_quad_mesh, quad_topology
from .validate import MeshReport, mesh_report, validate_refinement

__version__ = "0.1.0"

__all__ = [
    "FemAdaptError",
    "InfeasibleRefinementError",
    "InvalidMeshError",
    "InvalidProblemError",
    "MeshReadError",
    "SolverError",
    "EstimatorWarning",
    "MissingRegionsWarning",
    "RefinementProblem",
    "RefinementSolution",
    "QuadTopology",
    "MeshHistory",
    "RefinedMesh",
    "MeshReport",
    "apply_refinement",
    "mesh_report",
    "validate_refinement",
    "check_quad_mesh",
    "evaluate",
    "formulate",
    "naive_solution",
    "quad_topology",
    "region_costs",
    "solve",
    "__version__",
]
