"""`python -m hil.fault_matrix ...`, the same as `hil faults ...`."""
import sys

from hil.fault_matrix.cli import main

sys.exit(main())
