"""Evaluation: the paper's pose metrics, tables and plots, benchmarks, and ``chinet-eval``."""


from labkit.core.errors import LabError


class EvalError(LabError):
    """The one exception type of the eval package: missing ground truth, bad predictions."""


__all__ = ["EvalError"]
