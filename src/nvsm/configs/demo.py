"""Where the demos find their rendered data unless given ``--data`` (torch-free, as every module of
:mod:`nvsm.configs`, so that ``nvsm demo --help`` says it without torch).

Each demo profile other than ``default`` builds a small set of its own, so each has its own folder:
``nvsm demo --quick`` (160 + 40 images per occlusion level) and ``nvsm demo --real --quick`` (48 + 8)
build different sets and never reuse each other's. Both ``default`` profiles use the whole rendered
benchmark (:class:`nvsm.data.synth.SynthConfig`'s defaults, what ``nvsm data synth`` builds), the same
data, in :data:`nvsm.configs.synth.RENDERED_DATA`.
"""

from __future__ import annotations

from nvsm.configs.synth import RENDERED_DATA

__all__ = ["RENDERED_DATA", "demo_data"]


def demo_data(profile: str, real: bool = False) -> str:
    """The rendered dataset of the demo profile ``profile`` (``real``: of ``nvsm demo --real``):
    :data:`RENDERED_DATA` for ``default``, else ``data/synth-<profile>`` (``nvsm demo``) or
    ``data/synth-real-<profile>`` (``nvsm demo --real``)."""
    if profile == "default":
        return RENDERED_DATA
    return f"data/synth-{'real-' if real else ''}{profile}"
