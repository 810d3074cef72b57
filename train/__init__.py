"""Training of the single-view prior network: ``python -m train --help``."""
