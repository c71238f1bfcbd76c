import sys

from apfjax.cli import main

sys.exit(main(handle_signals=True))
