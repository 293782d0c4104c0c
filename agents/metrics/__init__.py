"""Metrics: the streaming metrics kernel (:mod:`.kernel`) and the metrics agent."""

from agents.metrics.kernel import MetricsBatch, MetricsKernel

__all__ = ["MetricsBatch", "MetricsKernel"]
