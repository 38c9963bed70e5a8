"""``python -m snowbench.cli``: the ``snowbench`` command."""

import sys

from snowbench.cli import console_main

if __name__ == "__main__":
    sys.exit(console_main())
