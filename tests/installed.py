"""The installed ``tiltlink`` console script, as a user runs it (test helper).

Beside the venv's Python, so a test runs what ``pip install`` put there, not the source tree on sys.path.
"""

from __future__ import annotations

import sys
from pathlib import Path


def tiltlink_argv(*args: str) -> list[str]:
    """argv for the installed console script with ``args``."""
    return [str(Path(sys.executable).with_name("tiltlink")), *args]
