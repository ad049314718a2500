"""Public entry point for the lifelong metrics: `limode.metrics.lifelong_metrics`."""
from limode.eval.metrics import held_curve, lifelong_metrics

__all__ = ["lifelong_metrics", "held_curve"]
