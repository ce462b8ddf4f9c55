"""Where ``nvsm bench`` runs its runs (torch-free, as every module of :mod:`nvsm.configs`:
``nvsm bench --help`` lists the executors without importing torch; :mod:`nvsm.bench.launch` launches them)."""

from __future__ import annotations

__all__ = ["EXECUTORS"]

EXECUTORS = ("pool", "submitit", "local")
"""The values of a profile's ``executor`` (``--executor``)."""
