"""``python -m skelmorph.cli``: the ``skelmorph`` command."""

import sys

from . import main

sys.exit(main())
