"""Evaluation: VLN-CE metrics (metrics.py); the runner and reports live beside it."""
