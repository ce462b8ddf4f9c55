"""``python -m nvsm.cli ...``: the ``nvsm`` command line (:func:`nvsm.cli.main`), as ``python -m nvsm``."""

import sys

from nvsm.cli import main

if __name__ == "__main__":
    sys.exit(main())
