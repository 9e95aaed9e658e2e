"""Markers shared by the test modules."""

from __future__ import annotations

import os

import pytest

#: The tests that play or capture audio through PortAudio: scripts/run-tests.sh
#: starts a JACK dummy server of the run's own (JACK_DEFAULT_SERVER=emacap-PID, which
#: libjack, so PortAudio, jack_lsp and jack_connect all follow) and sets EMACAP_JACK=1;
#: without it they are skipped (PortAudio must find JACK running when sounddevice is
#: first imported).
needs_jack = pytest.mark.skipif(not os.environ.get("EMACAP_JACK"),
                                reason="needs a JACK server (EMACAP_JACK=1, see scripts/run-tests.sh)")  # fmt: skip
