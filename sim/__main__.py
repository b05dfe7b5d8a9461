"""`python -m sim` / `swarm sim`: see :mod:`sim.process`."""

import sys

from sim.process import main

if __name__ == "__main__":
    sys.exit(main())
