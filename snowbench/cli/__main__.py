"""``python -m snowbench.cli``: the ``snowbench`` command."""

import sys

from snowbench.cli import main

sys.exit(main())
