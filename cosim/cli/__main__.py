"""``python -m districtfr.cosim.cli``: the ``cosim`` command."""
import sys

from districtfr.cosim.cli.main import main

sys.exit(main())
