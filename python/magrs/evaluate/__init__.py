"""Evaluation layer: the seed paper's Table I, figures, the demo and the
speed benchmark. Composes everything below it through the pipeline."""
