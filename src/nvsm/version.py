"""The package version (its own module, so that library modules can read it without importing the
:mod:`nvsm` package's ``__init__``, which imports them)."""

__version__ = "0.1.0"
