"""TIMR: Tracking by Iterative Multi-Refinements (pure core: no web, no viz)."""

__version__ = "0.1.0"
