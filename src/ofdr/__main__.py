"""``python -m ofdr``: the ``ofdr`` command line."""

import sys

from ofdr.cli import main

sys.exit(main())
