"""`python -m gridnerf ...` is the `gridnerf` console script."""
import sys

from .cli import main

sys.exit(main())
