"""python -m dustdata.sim.dustbench record ... (see dustdata.sim.dustbench.cli)."""
import sys

from dustdata.sim.dustbench.cli import main

sys.exit(main())
