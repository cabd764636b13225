"""slipdiff: geometry-aware demonstration augmentation with slippage-preserving deformation.

The names below are loaded on first use (PEP 562), so that importing the package, and with it the
command line, does not load torch, trimesh and mujoco until something needs them.
"""

import importlib

__version__ = "0.1.0"

_HOMES = {
    "errors": ("SlipdiffError", "MeshError", "FitError"),
    "mesh": ("Mesh", "prepare"),
    "fit": ("PlaneFit", "CylinderFit", "SphereFit", "fit_plane", "fit_cylinder", "fit_sphere"),
    "regions": ("Region", "detect_regions", "mesh_summary"),
    "objects": ("BUILTINS", "builtin_names", "load_builtin", "load_object"),
    "defaults": ("CATEGORIES",),
}
_HOME_OF = {name: module for module, names in _HOMES.items() for name in names}
__all__ = list(_HOME_OF)


def __getattr__(name: str):
    module = _HOME_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'slipdiff' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups find it directly
    return value


def __dir__():
    return sorted(list(globals()) + __all__)
