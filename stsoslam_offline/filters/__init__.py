"""Estimators, keyed by name (``FILTERS``); see ``base.SlamFilter``."""
