"""`python -m caveflow`: the command line."""

import sys

from caveflow.core.cli import main

sys.exit(main())
