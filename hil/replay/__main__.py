"""`python -m hil.replay LOG ...`: the same command as `hil replay LOG ...`."""
import sys

from .cli import main

sys.exit(main())
