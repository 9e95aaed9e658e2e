"""The export's fast paths give the bytes of the general ones: the 16-bit WAV encoder
is soundfile's to the byte, and a trial's audio read as integers is ``read_wav``'s."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from emacap.export.corpus import _read_speech_source
from emacap.export.files import pcm16_wav
from emacap.formats.wav import read_wav


def _soundfile_wav(audio: np.ndarray, rate_hz: int) -> bytes:
    buf = io.BytesIO()
    sf.write(buf, audio, rate_hz, subtype="PCM_16", format="WAV")
    return buf.getvalue()


STEPS = np.arange(-32768, 32768, dtype=np.float64)


@pytest.mark.parametrize("offset", [0.0, 0.5, -0.5, 0.25, 0.999, 1e-6])
def test_pcm16_on_and_between_every_step(offset: float) -> None:
    x = np.clip(((STEPS + offset) / 32768).astype(np.float32), -1.0, 1.0)
    assert pcm16_wav(x, 16000) == _soundfile_wav(x, 16000)


def test_pcm16_just_off_the_steps_and_at_full_scale() -> None:
    """Where libsndfile's rounding at 32 bits differs from rounding at 16: one float32
    step on either side of each int16 step, tiny values, ±1 and -0."""
    on = (STEPS / 32768).astype(np.float32)
    tiny = np.nextafter(np.float32(-3 / 32768), np.float32(2)) + np.arange(400, dtype=np.float32) * np.float32(2e-9)
    for x in (np.nextafter(on, np.float32(-2)), np.nextafter(on, np.float32(2)), tiny,
              np.array([1.0, -1.0, 0.0, -0.0], np.float32), np.zeros(0, np.float32)):  # fmt: skip
        x = np.clip(x, -1.0, 1.0)
        assert pcm16_wav(x, 48000) == _soundfile_wav(x, 48000)


@given(arrays(np.float32, st.integers(0, 3000),
              elements=st.floats(-1.0, 1.0, width=32, allow_subnormal=True)),
       st.sampled_from([8000, 16000, 22050, 44100, 48000]))  # fmt: skip
def test_pcm16_any_audio(x: np.ndarray, rate: int) -> None:
    assert pcm16_wav(x, rate) == _soundfile_wav(x, rate)


@pytest.mark.parametrize("subtype", ["PCM_16", "PCM_24", "FLOAT"])
def test_speech_read_is_read_wavs(tmp_path: Path, subtype: str) -> None:
    rng = np.random.default_rng(4)
    audio = np.clip(rng.normal(0, 0.3, (4801, 2)), -1, 1).astype(np.float32)
    audio[:3, 0] = [-1.0, 1.0, 0.0]
    wav = tmp_path / "0001.wav"
    sf.write(wav, audio, 48000, subtype=subtype)
    samples, rate = _read_speech_source(str(wav), str(tmp_path / "0001.pos"))
    expected, expected_rate = read_wav(wav)
    assert rate == expected_rate == 48000.0
    assert samples is not None and samples.dtype == expected.dtype == np.float32
    np.testing.assert_array_equal(samples, expected)


def test_unreadable_wav_is_a_warning(tmp_path: Path) -> None:
    wav = tmp_path / "0001.wav"
    wav.write_bytes(b"")  # what a crash leaves
    with pytest.warns(UserWarning, match="cannot read audio.*reading 0001.pos without audio"):
        assert _read_speech_source(str(wav), str(tmp_path / "0001.pos")) == (None, None)
