"""`python -m sim_server FLEET ...`: the same as `fleet sim FLEET ...`."""

import logging
import sys

from .node import main

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    sys.exit(main())
