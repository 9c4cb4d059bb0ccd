"""``python -m seqampc.cli``: the ``seqampc`` command."""

import sys

from seqampc.cli import main

sys.exit(main())
