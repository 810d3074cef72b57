"""`python -m fusion_jax reconstruct ...`: the same as the fusion-jax console command."""

import sys

from .cli import main

sys.exit(main())
