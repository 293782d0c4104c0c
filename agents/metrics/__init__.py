"""Metrics: the streaming metrics kernel (:mod:`.kernel`) and the metrics agent."""

from agents.metrics.kernel import MetricsKernel

__all__ = ["MetricsKernel"]
