"""`python -m aoctl` runs the command line."""

import sys

from aoctl.cli.main import main

sys.exit(main())
