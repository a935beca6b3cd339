"""Numpy reference implementations: what the compiled kernel must reproduce (docs/design.md §3)."""
