"""The compiled kernel (tiltlink/core/kernel.c) through cffi; everything else is in pyproject.toml."""

from setuptools import setup

setup(cffi_modules=["tiltlink/core/_build.py:ffibuilder"])
