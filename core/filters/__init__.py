"""Correlation-filter building blocks: the per-frequency solver, ADMM trainers, sub-pixel peak."""
