"""`python -m gridnerf.cli ...` is the `gridnerf` console script (as `python -m gridnerf` is)."""
import sys

from . import main

sys.exit(main())
