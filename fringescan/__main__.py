"""``python -m fringescan`` runs the command line."""

import sys

from fringescan.app.cli import main

sys.exit(main())
