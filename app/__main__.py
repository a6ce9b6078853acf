"""``python -m fringescan.app [PROJECT_OR_SESSION]`` opens the desktop application.

The same as ``fringescan gui``; the command line is ``fringescan`` (or
``python -m fringescan``).
"""

import argparse
import sys

from fringescan.app.cli_gui import add_commands

parser = argparse.ArgumentParser(prog="python -m fringescan.app")
add_commands(parser.add_subparsers(dest="command"))
args = parser.parse_args(["gui", *sys.argv[1:]])
sys.exit(args.func(args))
