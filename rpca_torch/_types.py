"""Names of the choices the public API accepts."""

WEIGHTINGS = ("inverse", "uniform")
KNN_BACKENDS = ("auto", "brute", "kdtree", "torch_cluster")
