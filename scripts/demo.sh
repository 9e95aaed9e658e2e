#!/usr/bin/env bash
# The main job on the built-in simulator: record a short simulated AG501 session,
# then show what it holds (the session's trials, the first trial in detail, its
# EMA-audio sync and a picture of it), export a corpus, and record a short
# session live with emacap record --auto.
set -eu
BIN=${1:-.venv/bin}
cd "$(dirname "$0")/.."
out=demo-session
rm -rf "$out"
"$BIN/emacap" simulate --out "$out" --trials 3 --seconds 5 --seed 1 --drift-ppm 40 --offset-ms 12 --dropout-rate 0.0005
echo
"$BIN/emacap" info "$out"
echo
"$BIN/emacap" info "$out/trials/0001.pos"
echo
"$BIN/emacap" sync check --pos "$out/trials/0001.pos" --wav "$out/trials/0001.wav"
"$BIN/emacap" plot trial "$out/trials/0001.pos" -o "$out/trials/0001.png"
echo
# a session recorded live from the simulator, one trial per prompt, with no key
# presses (drop --auto for the interactive recorder: space starts and stops a trial)
printf 'The birch canoe slid on the smooth planks.\nGlue the sheet to the dark blue background.\n' > "$out/prompts.txt"
"$BIN/emacap" record --device "sim://?seed=2" --protocol "$out/prompts.txt" --subject demo \
    --out "$out/recorded" --auto
echo
"$BIN/emacap" info "$out/recorded"
echo
# a training corpus of both sessions (docs/corpus-format.md) and its check; the
# simulated dropouts are NaN frames, hence --allow-nan
"$BIN/emacap" export "$out" "$out/recorded" --out "$out/corpus"
"$BIN/emacap" export --check "$out/corpus" --allow-nan
echo
echo "Session written to $out/ (session.json, trials/NNNN.h5 + AG501-style .pos/.wav, ground truth in trials/NNNN.truth.npz)."
echo "Picture of trial 1: $out/trials/0001.png"
echo "Recorded session: $out/recorded/ (session.json, trials/NNNN.h5 + .pos/.wav; docs/session-format.md)"
echo "Training corpus of both: $out/corpus/ (docs/corpus-format.md)"
echo "Next: $BIN/emacap qa $out   (sensor quality of every trial)"
