"""The compiled kernel (tiltlink/core/*.c, built by tiltlink/core/_build.py) through cffi; everything else is in pyproject.toml."""

from setuptools import setup

setup(cffi_modules=["tiltlink/core/_build.py:ffibuilder"])
