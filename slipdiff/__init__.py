"""slipdiff: geometry-aware demonstration augmentation with slippage-preserving deformation."""

from .errors import FitError, MeshError, SlipdiffError
from .fit import CylinderFit, PlaneFit, SphereFit, fit_cylinder, fit_plane, fit_sphere
from .mesh import Mesh, prepare
from .objects import BUILTINS, CATEGORIES, builtin_names, load_builtin, load_object
from .regions import Region, detect_regions, mesh_summary

__version__ = "0.1.0"
__all__ = [
    "SlipdiffError", "MeshError", "FitError",
    "Mesh", "prepare",
    "PlaneFit", "CylinderFit", "SphereFit", "fit_plane", "fit_cylinder", "fit_sphere",
    "Region", "detect_regions", "mesh_summary",
    "BUILTINS", "CATEGORIES", "builtin_names", "load_builtin", "load_object",
]
