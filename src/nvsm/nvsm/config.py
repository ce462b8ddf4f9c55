"""NVSM's settings (:class:`NVSMConfig`, saved in every run's ``config.json``): the class lives in the
torch-free :mod:`nvsm.configs.nvsm` (``nvsm train --help`` builds its options without torch) and
is re-exported here, with the settings a resumed run may change."""

from __future__ import annotations

from nvsm.configs.nvsm import REGIONS, NVSMConfig  # noqa: F401  (re-exported)

RESUME_FREE = ("rounds", "extra_rounds", "max_minutes", "device", "num_workers", "epochs")
"""Settings a resumed NVSM run may change (how many rounds and where it trains)."""
