"""Markers shared by the test modules."""

from __future__ import annotations

import os

import pytest

#: The tests that play or capture audio through PortAudio: scripts/run-tests.sh
#: starts a JACK dummy server and sets EMACAP_JACK=1; without it they are skipped
#: (PortAudio must find JACK running when sounddevice is first imported).
needs_jack = pytest.mark.skipif(not os.environ.get("EMACAP_JACK"),
                                reason="needs a JACK server (EMACAP_JACK=1, see scripts/run-tests.sh)")  # fmt: skip
