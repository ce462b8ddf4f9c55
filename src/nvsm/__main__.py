"""``python -m nvsm ...``: the ``nvsm`` command line (:func:`nvsm.cli.main`).

This is also what ``torchrun --nproc-per-node N -m nvsm train ...`` runs in each of its N processes
(data-parallel training, docs/distributed.md).
"""

import sys

from nvsm.cli import main

if __name__ == "__main__":
    sys.exit(main())
