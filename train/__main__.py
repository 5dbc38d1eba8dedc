"""`python -m contextflow.train` (what torchrun runs): the contextflow-train command."""

import sys

from .cli import main

sys.exit(main())
