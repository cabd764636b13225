"""Errors slipdiff raises for bad input: one line that names the problem and what to do."""


class SlipdiffError(Exception):
    """Base class of every error slipdiff reports to a user (the CLI prints it without a traceback)."""


class MeshError(SlipdiffError):
    """A mesh that cannot be read or repaired into a closed 2-manifold solid."""


class FitError(SlipdiffError):
    """A primitive fit that has too few or degenerate points."""
