"""``python -m fwm``: the same as the ``fwm`` console script."""

import sys

from fwm.cli import main

sys.exit(main())
