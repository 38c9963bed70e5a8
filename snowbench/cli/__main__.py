"""``python -m snowbench.cli``: the ``snowbench`` command."""

import sys

from snowbench.cli import main

if __name__ == "__main__":
    sys.exit(main())
