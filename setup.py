"""The one compiled part of lmid, the estimator's event parser (protocol/_event_columns.c), built
where a C compiler and the Python headers exist. It is optional: where the build fails, setuptools
warns and the install goes on, and lmid uses the pure-Python parser, which gives identical results
(`protocol.event_columns`).

Everything else is in pyproject.toml; setuptools takes C extensions from here.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension("protocol._event_columns", ["protocol/_event_columns.c"], extra_compile_args=["-O3"], optional=True)
    ]
)
