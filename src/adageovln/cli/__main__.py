"""`python -m adageovln.cli`: the `adageovln` command."""

import sys

from adageovln.cli import main

sys.exit(main())
