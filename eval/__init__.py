"""Evaluation: the paper's pose metrics, tables and plots, benchmarks, and ``chinet-eval``."""


class EvalError(Exception):
    """The one exception type of the eval package: missing ground truth, bad predictions."""


__all__ = ["EvalError"]
