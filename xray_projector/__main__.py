"""``python -m xray_projector``: the command line of the compute engine."""

import sys

from .compute.cli import main

sys.exit(main())
