"""The runs of a benchmark profile (:class:`Job`) and its results file's format; the profile itself
(:class:`BenchConfig`) is an experiment of :mod:`nvsm.experiments`."""

from __future__ import annotations

from dataclasses import dataclass

from nvsm.experiments.bench import PROFILE_DIR, BenchConfig

__all__ = ["PROFILE_DIR", "RESULTS_FORMAT", "BenchConfig", "Job"]

RESULTS_FORMAT = 1


@dataclass(frozen=True)
class Job:
    method: str
    category: str  # "all" for gene
    shots: int
    seed: int

    @property
    def key(self) -> str:
        return f"{self.method}/{self.category}/shots{self.shots}_seed{self.seed}"

    @staticmethod
    def from_key(key: str) -> Job:
        """The job of a run key ``method/category/shotsN_seedM``."""
        method, category, rest = key.split("/")
        shots, seed = rest.removeprefix("shots").split("_seed")
        return Job(method, category, int(shots), int(seed))
