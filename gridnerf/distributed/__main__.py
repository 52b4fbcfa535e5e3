"""`python -m gridnerf.distributed ...`: the data-parallel scaling measurement (gridnerf.distributed.scaling)."""
import sys

from .scaling import main

sys.exit(main())
