"""The export takes a session as ``emacap record`` writes it (``session.json`` with
each trial's files): speech trials with a wanted status, their prompts as text,
calibration trials left out, the stored sync model used."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from emacap.acquisition import Prompt, Protocol, Session, TrialKind
from emacap.export import ExportSettings, export_corpus
from emacap.export.sources import list_utterances
from emacap.model import AudioBlock
from emacap.simulators import SimConfig, simulate_trial


def _store(active, rec) -> None:  # noqa: ANN001
    """Feed a simulated trial to a session trial as a device and a sound card would."""
    audio, step = rec.audio, 960
    per_frames = len(rec.frames) / len(audio)
    for a in range(0, len(audio), step):
        f0, f1 = int(a * per_frames), int(min(a + step, len(audio)) * per_frames)
        if f1 > f0:
            active.write_frames(rec.frames[f0:f1])
        active.write_audio(AudioBlock(a, audio[a : a + step], rec.audio_rate_hz))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rec") / "S07"
    proto = Protocol((Prompt("p1", "A dog."), Prompt("p2", "a cat")), ("normal", "fast"),
                     calibration=(TrialKind.REST,))  # fmt: skip
    rec, _ = simulate_trial(SimConfig(seed=3), 2.0)
    with Session.create(d, subject="S07", layout=rec.layout, protocol=proto) as s:
        for i, planned in enumerate(proto.plan()):
            trial = s.start_trial(planned)
            _store(trial, simulate_trial(SimConfig(seed=10 + i), 2.0)[0])
            trial.stop("bad" if i == 2 else "ok")
    return d


def test_speech_trials_with_their_prompts_and_status(recorded: Path) -> None:
    m = json.loads((recorded / "session.json").read_text("utf-8"))
    kinds = [t["kind"] for t in m["trials"]]
    assert kinds[0] == "rest" and kinds.count("speech") == 4
    utts = list_utterances([recorded])
    # the rest trial and the trial marked bad are no utterances
    assert len(utts) == 3 and {u.status for u in utts} == {"ok"}
    assert all(u.path.endswith(".pos") and "/trials/" in u.path for u in utts)
    assert sorted({u.text for u in utts}) == ["A dog.", "a cat"]
    assert len(list_utterances([recorded], statuses=("ok", "bad"))) == 4


def test_a_recorded_session_exports_with_its_sync_and_grouped_prompts(
    recorded: Path, tmp_path: Path
) -> None:
    out = tmp_path / "corpus"
    export_corpus([recorded], out, ExportSettings(), workers=1)
    lines = [json.loads(x) for x in (out / "manifest.jsonl").read_text("utf-8").splitlines()]
    assert len(lines) == 3 and all(not x["sync"]["assumed"] for x in lines)
    # each utterance uses its trial's stored sync model, as the session manifest has it
    session = json.loads((recorded / "session.json").read_text("utf-8"))
    stored = {t["name"]: t["sync"]["quality"]["method"] for t in session["trials"]}
    assert [x["sync"]["method"] for x in lines] == [stored[x["trial"]] for x in lines]
    by_text: dict[str, set[str]] = {}
    for x in lines:
        by_text.setdefault(x["text"].lower().strip(". "), set()).add(x["split"])
    assert all(len(splits) == 1 for splits in by_text.values())  # repetitions share a split
    ema = np.load(out / "ema" / f"{lines[0]['id']}.npy")
    assert ema.shape == (lines[0]["n_frames"], 10, 3) and np.isfinite(ema).any()
