"""Prefect flows: ``annotate`` (a dataset run) and its per-video subflow."""
