"""The ``slip`` command line: one module per group of verbs; ``main`` is the entry point."""

from .main import main

__all__ = ["main"]
