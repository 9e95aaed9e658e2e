"""A trial's AG501-style .pos copy keeps its timing: the device counter runs across
trials, a .pos counts its samples from 0, so the sync model stored in the copy is
renumbered with it. (It was not: every frame of a copy mapped to the audio
``first seq`` frames early, and the export inherited the shift.)"""

from __future__ import annotations

import json

import numpy as np

from emacap.acquisition import Session
from emacap.formats import read_recording
from emacap.model import AudioBlock, FrameBlock
from emacap.simulators import SimConfig, simulate_trial
from emacap.sync.result import SyncResult, renumbered_record


def _later_in_the_stream(frames: FrameBlock, first_seq: int) -> FrameBlock:
    return FrameBlock(seq=frames.seq + first_seq, device_time_ns=frames.device_time_ns,
                      host_time_ns=frames.host_time_ns, positions=frames.positions,
                      angles=frames.angles, rms=frames.rms, flags=frames.flags,
                      extra=frames.extra)  # fmt: skip


def test_the_pos_copy_maps_every_frame_to_the_audio_the_trial_file_does(tmp_path) -> None:
    rec, _ = simulate_trial(SimConfig(seed=4, clock_offset_s=0.08), 2.5)
    # a multiple of the pulse period: the device pulses at seq % 250 == 0 whatever its start
    frames = _later_in_the_stream(rec.frames, 12_250)
    with Session.create(tmp_path / "s", subject="S1", layout=rec.layout) as session:
        trial = session.start_trial("a prompt")
        per = len(frames) / len(rec.audio)
        for a in range(0, len(rec.audio), 960):
            f0, f1 = int(a * per), int(min(a + 960, len(rec.audio)) * per)
            if f1 > f0:
                trial.write_frames(frames[f0:f1])
            trial.write_audio(AudioBlock(a, rec.audio[a : a + 960], rec.audio_rate_hz))
        trial.stop()
    m = json.loads((tmp_path / "s" / "session.json").read_text("utf-8"))
    stored = SyncResult.from_dict(m["trials"][0]["sync"])
    assert stored.quality.method == "pulses"
    copy = read_recording(tmp_path / "s" / "trials" / "0001.pos")
    assert copy.frames.seq[0] == 0
    in_copy = SyncResult.from_recording(copy)
    assert in_copy is not None
    np.testing.assert_allclose(in_copy.model.position(copy.frames.seq),
                               stored.model.position(frames.seq), atol=1e-6)  # fmt: skip
    # and that is where the simulator put each frame: 80 ms into the audio
    assert abs(in_copy.model.position(np.array([0]))[0] - 0.08 * rec.audio_rate_hz) < 0.5


def test_renumbering_moves_every_segment_and_nothing_else() -> None:
    record = {"model": {"version": 1, "segments": [{"seq_start": 10, "seq_end": 20, "offset": 1.5},
                                                   {"seq_start": 20, "seq_end": 30}]},
              "quality": {"method": "pulses", "segments": [{"seq_start": 10, "seq_end": 30}]}}  # fmt: skip
    out = renumbered_record(record, 10)
    assert [(s["seq_start"], s["seq_end"]) for s in out["model"]["segments"]] == [(0, 10), (10, 20)]
    assert out["model"]["segments"][0]["offset"] == 1.5 and out["quality"]["method"] == "pulses"
    assert out["quality"]["segments"] == [{"seq_start": 0, "seq_end": 20}]
    assert record["model"]["segments"][0]["seq_start"] == 10  # the input is untouched
