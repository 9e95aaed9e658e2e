"""WAV reading and writing through soundfile: round trips, clipping, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from emacap.errors import FormatError, UsageError
from emacap.formats.wav import WavWriter, read_wav, wav_info, wav_levels, write_wav
from emacap.model import AudioBlock


def test_float_round_trip_is_exact(tmp_path: Path) -> None:
    x = np.random.default_rng(0).uniform(-1, 1, (4800, 2)).astype(np.float32)
    write_wav(tmp_path / "a.wav", x, 48000, subtype="FLOAT")
    y, rate = read_wav(tmp_path / "a.wav")
    assert rate == 48000.0 and y.dtype == np.float32
    np.testing.assert_array_equal(y, x)
    assert [p.name for p in tmp_path.iterdir()] == ["a.wav"]


def test_pcm16_quantises_and_clips(tmp_path: Path) -> None:
    x = np.array([0.0, 0.5, -0.5, 1.7, -3.0], np.float32)  # mono, out-of-range values
    write_wav(tmp_path / "m.wav", x, 16000)
    y, _ = read_wav(tmp_path / "m.wav")
    assert y.shape == (5, 1)
    np.testing.assert_allclose(y[:, 0], [0, 0.5, -0.5, 32767 / 32768, -1.0], atol=1 / 32768)
    assert wav_info(tmp_path / "m.wav") == (5, 1, 16000.0, "PCM_16")


def test_writer_appends_blocks(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    blocks = [rng.uniform(-0.9, 0.9, (n, 2)).astype(np.float32) for n in (480, 0, 17)]
    with WavWriter(tmp_path / "w.wav", 48000, 2, subtype="FLOAT") as w:
        w.write(blocks[0])
        w.flush()
        assert read_wav(tmp_path / "w.wav")[0].shape == (480, 2)
        w.write(AudioBlock(480, blocks[1]).samples)
        w.write(AudioBlock(480, blocks[2]))
        with pytest.raises(UsageError, match="channels"):
            w.write(np.zeros((3, 1), np.float32))
    assert w.n_samples == 497 and w.closed
    np.testing.assert_array_equal(read_wav(tmp_path / "w.wav")[0], np.concatenate(blocks))


def test_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.wav"
    bad.write_bytes(b"RIFF\x10\x00\x00\x00WAVEjunkjunk")
    with pytest.raises(FormatError) as ei:
        read_wav(bad)
    assert ei.value.path == str(bad)
    with pytest.raises(FormatError, match="nope.wav"):
        read_wav(tmp_path / "nope.wav")
    with pytest.raises(UsageError, match="whole number"):
        write_wav(tmp_path / "r.wav", np.zeros(3), 44100.5)
    assert not (tmp_path / "r.wav").exists()


def test_wav_levels_streams_blocks(tmp_path: Path) -> None:
    x = np.random.default_rng(2).uniform(-0.8, 0.8, (10_001, 2)).astype(np.float32)
    x[5000, 1] = -0.95
    write_wav(tmp_path / "l.wav", x, 48000, subtype="FLOAT")
    peak, rms, n = wav_levels(tmp_path / "l.wav", block_frames=1024)
    assert n == 10_001
    np.testing.assert_allclose(peak, np.abs(x).max(axis=0))
    np.testing.assert_allclose(rms, np.sqrt(np.mean(x.astype(np.float64) ** 2, axis=0)))
    with pytest.raises(FormatError, match="nope"):
        wav_levels(tmp_path / "nope.wav")


def test_lossless_subtype_keeps_16_bit_audio_16_bit_and_float_audio_float(tmp_path) -> None:
    from emacap.formats.wav import lossless_subtype

    pcm = (np.arange(-32768, 32768, 7, dtype=np.float32) / 32768)[:, None]
    assert lossless_subtype(pcm) == "PCM_16"
    write_wav(tmp_path / "p.wav", pcm, 48000, lossless_subtype(pcm))
    back, _ = read_wav(tmp_path / "p.wav")
    assert wav_info(tmp_path / "p.wav")[3] == "PCM_16" and np.array_equal(back, pcm)
    for not16 in (pcm + np.float32(2**-20), np.array([[1.0]], np.float32)):  # between steps; +1.0
        assert lossless_subtype(not16) == "FLOAT"
        write_wav(tmp_path / "f.wav", not16, 48000, lossless_subtype(not16))
        back, _ = read_wav(tmp_path / "f.wav")
        assert np.array_equal(back, not16)


def test_lossless_subtype_looks_at_every_block() -> None:
    from emacap.formats.wav import _CHECK_BLOCK, lossless_subtype

    pcm = np.zeros((2 * _CHECK_BLOCK + 5, 2), np.float32)
    assert lossless_subtype(pcm) == "PCM_16"
    pcm[-1, 1] = np.float32(2**-20)  # in the last, short block
    assert lossless_subtype(pcm) == "FLOAT"
