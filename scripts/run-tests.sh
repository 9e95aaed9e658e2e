#!/usr/bin/env bash
# The whole test suite: ruff, mypy, then pytest with a JACK dummy server running
# (PortAudio's real-time device for the audio tests). JACK is stopped afterwards.
set -u
BIN=${1:-.venv/bin}
cd "$(dirname "$0")/.."
export QT_QPA_PLATFORM=offscreen
export PYTHONDONTWRITEBYTECODE=1

echo "== ruff"; "$BIN/ruff" check emacap tests benchmarks || exit 1
echo "== mypy"; "$BIN/mypy" || exit 1

# Each run has its own JACK server, named after this shell (jackd -n), so two runs on
# one machine never share one (libjack, and so PortAudio's JACK host API, jack_lsp and
# jack_connect, all connect to $JACK_DEFAULT_SERVER). It is stopped afterwards.
jack_pid=""
cleanup() { [ -n "$jack_pid" ] && kill "$jack_pid" 2>/dev/null && wait "$jack_pid" 2>/dev/null; }
trap cleanup EXIT
if command -v jackd >/dev/null; then
  export JACK_DEFAULT_SERVER="emacap-$$"
  jack_log="${TMPDIR:-/tmp}/emacap-jackd-$$.log"
  echo "== starting JACK server $JACK_DEFAULT_SERVER (dummy driver, 48 kHz)"
  JACK_NO_AUDIO_RESERVATION=1 jackd -n "$JACK_DEFAULT_SERVER" --no-realtime \
    -d dummy -r 48000 -p 480 -C 2 -P 2 >"$jack_log" 2>&1 &
  jack_pid=$!
  if ! timeout 15 jack_wait -w -t 15 >/dev/null 2>&1; then
    echo "JACK did not start; audio tests will be skipped (log: $jack_log)"
  else
    export EMACAP_JACK=1
  fi
else
  echo "jackd not installed: audio tests will be skipped (make sysdeps installs it)"
fi

# The official BIDS validator for tests/test_bids.py (installed once into the cache).
echo "== bids-validator"
if EMACAP_BIDS_VALIDATOR=$(bash scripts/bids-validator.sh); then
  export EMACAP_BIDS_VALIDATOR
else
  echo "bids-validator could not be installed: the BIDS validation tests will fail"
fi

echo "== pytest"
"$BIN/python" -m pytest -q -p no:cacheprovider "${@:2}"
