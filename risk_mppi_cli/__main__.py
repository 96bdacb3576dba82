"""``python -m risk_mppi_cli``: the ``risk-mppi`` command."""

import sys

from risk_mppi_cli import main

sys.exit(main())
