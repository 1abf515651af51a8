"""``python -m fleet COMMAND ...``: the launcher starts its children this way."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
