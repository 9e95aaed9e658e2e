"""``python -m emacap.simulators.soak record ...``: the soak's recorder process."""

import signal
import sys

from .recorder_process import record_main

if sys.argv[1:2] == ["record"]:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    sys.exit(record_main(sys.argv[2:]))
sys.exit(
    f"usage: python -m emacap.simulators.soak record ...: the soak's recorder process "
    f"({sys.argv[1:2]})"
)
