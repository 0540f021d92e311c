"""``python -m bsm_ml.cli ...``: the same as the ``bsm-ml`` command."""

import sys

from bsm_ml.cli import main

if __name__ == "__main__":
    sys.exit(main())
