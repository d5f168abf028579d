"""``python -m cqi``: the ``cqi`` command."""

import sys

from cqi.cli import main

sys.exit(main())
