#!/usr/bin/env bash
# The main job on the built-in simulator: record a short simulated AG501 session,
# then show what it holds (the session's trials, then the first trial in detail).
set -eu
BIN=${1:-.venv/bin}
cd "$(dirname "$0")/.."
out=demo-session
rm -rf "$out"
"$BIN/emacap" simulate --out "$out" --trials 3 --seconds 5 --seed 1
echo
"$BIN/emacap" info "$out"
echo
"$BIN/emacap" info "$out/0001.pos"
echo
echo "Session written to $out/ (AG501-style NNNN.pos + NNNN.wav, ground truth in NNNN.truth.npz)."
echo "Next: $BIN/emacap sync check --pos $out/0001.pos --wav $out/0001.wav"
