"""The one compiled part of lmid: the estimator's event parser (protocol/_event_columns.c).

Everything else is in pyproject.toml; setuptools takes C extensions from here.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("protocol._event_columns", ["protocol/_event_columns.c"], extra_compile_args=["-O3"])])
