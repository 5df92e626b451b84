"""Evaluation: set metrics against ground truth, closed-loop and worst-case rollouts, figures.

``plots`` (matplotlib) is imported only when one of its functions is asked for.
"""
from .metrics import SetComparison, compare_sets, false_safe, iou, safe_set_recovered
from .rollouts import RolloutResult, rollout, worst_case_rollout

_PLOTS = ("plot_safe_sets", "plot_rollouts", "plot_ablation")


def __getattr__(name: str):
    if name in _PLOTS:
        from . import plots
        return getattr(plots, name)
    raise AttributeError(f"module 'robustreach.evaluate' has no attribute {name!r}")


__all__ = ["safe_set_recovered", "false_safe", "iou", "compare_sets", "SetComparison", "RolloutResult",
           "rollout", "worst_case_rollout", *_PLOTS]
