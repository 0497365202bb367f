"""The benchmarks (``python -m bench.<name>``) and what they share."""

import sys

GATEWAY_CMD = (sys.executable, "-m", "roverguard.gateway.cli", "gateway")
"""The gateway process as an operator starts it (add ``--config FILE --quiet``)."""
