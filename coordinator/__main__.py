"""`python -m coordinator` / `swarm coordinator`: see :mod:`coordinator.process`."""

import sys

from coordinator.process import main

if __name__ == "__main__":
    sys.exit(main())
