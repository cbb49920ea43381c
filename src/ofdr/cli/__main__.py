"""``python -m ofdr.cli``: the ``ofdr`` command line (as ``python -m ofdr``)."""

import sys

from ofdr.cli import main

sys.exit(main())
