"""The Rerun side: the logger (off the real-time path) and reading recordings back."""

__all__: list[str] = []
