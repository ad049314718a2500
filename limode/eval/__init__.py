"""Evaluation: parallel rollouts, LIBERO's lifelong metrics, figures."""
from limode.eval.metrics import held_curve, lifelong_metrics

__all__ = ["lifelong_metrics", "held_curve"]
