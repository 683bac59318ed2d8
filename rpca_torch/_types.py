"""The choices the public API accepts, as Literal types and their tuples of names.

Each is a ``Literal`` type for annotations and, derived from it by ``typing.get_args`` so that the
two cannot drift apart, the tuple of names that the checks and the command line use.
"""

from typing import Literal, get_args

Weighting = Literal["inverse", "uniform"]
KnnBackend = Literal["auto", "brute", "kdtree", "pykdtree", "torch_cluster", "grid"]
EigenSolver = Literal["auto", "eigh", "closed_form"]
KCriterion = Literal["residual", "eigenentropy", "surface_variation"]

WEIGHTINGS = get_args(Weighting)
KNN_BACKENDS = get_args(KnnBackend)
EIGEN_SOLVERS = get_args(EigenSolver)
K_CRITERIA = get_args(KCriterion)
