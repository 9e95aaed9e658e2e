"""Audio capture through PortAudio against a real JACK server (dummy driver).

scripts/run-tests.sh starts ``jackd --no-realtime -d dummy -r 48000 -p 480 -C 2 -P 2``
and sets EMACAP_JACK=1; without it these tests are skipped, because PortAudio
must find JACK running when sounddevice is first imported.
"""

from __future__ import annotations

import subprocess
import threading
import time

import numpy as np
import pytest
from markers import needs_jack

from emacap.errors import DeviceNotAvailableError, UsageError
from emacap.model import AudioBlock

pytestmark = needs_jack

RATE = 48000
BLOCK = 480


def _code(k: np.ndarray) -> np.ndarray:
    """(n, 2) float32 that names sample index k exactly; never 0, so silence is 'not yet'."""
    return np.stack([(k % 4096 + 1) / 8192, ((k // 4096) % 4096 + 1) / 8192], -1).astype(np.float32)


def _decode(x: np.ndarray) -> np.ndarray:
    lo = np.round(x[:, 0] * 8192).astype(np.int64) - 1
    hi = np.round(x[:, 1] * 8192).astype(np.int64) - 1
    return hi * 4096 + lo


class Player:
    """A PortAudio output stream playing the index code, with its DAC times."""

    def __init__(self) -> None:
        import sounddevice as sd

        self.k = 0
        self.dac: list[tuple[int, float]] = []
        self.stream = sd.OutputStream(device="system", samplerate=RATE, channels=2,
                                      blocksize=BLOCK, dtype="float32", callback=self._cb)

    def _cb(self, outdata, frames, time_info, status) -> None:
        outdata[:] = _code(np.arange(self.k, self.k + frames))
        self.dac.append((self.k, time_info.outputBufferDacTime))
        self.k += frames


def _jack_ports() -> tuple[list[str], list[str]]:
    """(our output ports, our input ports): PortAudio's, not the dummy driver's."""
    out = subprocess.run(["jack_lsp"], capture_output=True, text=True, check=True).stdout.split()
    mine = [p for p in out if not p.startswith("system:")]
    return sorted(p for p in mine if ":out_" in p), sorted(p for p in mine if ":in_" in p)


def _collect(cap, n_samples: int) -> list[AudioBlock]:
    blocks: list[AudioBlock] = []
    while sum(len(b) for b in blocks) < n_samples:
        b = cap.read(timeout=2.0)
        assert b is not None, "no audio from JACK"
        blocks.append(b)
    return blocks


def test_lists_jack_devices():
    from emacap.devices.audio import find_input_device, list_audio_devices

    devs = list_audio_devices()
    jack = [d for d in devs if d["hostapi"] == "JACK Audio Connection Kit"]
    assert jack and jack[0]["max_input_channels"] >= 2 and jack[0]["max_output_channels"] >= 2
    assert set(devs[0]) == {"index", "name", "hostapi", "max_input_channels",
                            "max_output_channels", "default_samplerate", "default_input",
                            "default_output"}
    assert find_input_device("SYST", 2)["index"] == find_input_device(jack[0]["index"])["index"]
    assert find_input_device(str(jack[0]["index"]))["name"] == jack[0]["name"]


def test_bad_device_choices_are_clear():
    from emacap.devices.audio import AudioCapture, find_input_device

    with pytest.raises(DeviceNotAvailableError, match=r"matching 'no-such-card' \(input devices: .*system"):
        find_input_device("no-such-card")
    with pytest.raises(DeviceNotAvailableError, match="index 999"):
        AudioCapture(999).start()
    with pytest.raises(DeviceNotAvailableError, match="3 requested"):
        find_input_device("system", channels=3)
    with pytest.raises(UsageError, match="channels=3"):
        AudioCapture("system", channels=3)


def _collect_heard(cap, n_heard: int, deadline_s: float = 60.0) -> list[AudioBlock]:
    """Blocks until ``n_heard`` samples came through the loopback on both channels (a
    jack_connect takes effect when JACK gets to it: late on a loaded machine)."""
    blocks: list[AudioBlock] = []
    heard = 0
    deadline = time.monotonic() + deadline_s
    while heard < n_heard:
        assert time.monotonic() < deadline, f"only {heard} samples came through the loopback"
        b = cap.read(timeout=2.0)
        assert b is not None, "no audio from JACK"
        blocks.append(b)
        heard += int((b.samples != 0).all(axis=1).sum())
    return blocks


def _loopback_capture():
    """Capture through a jack_connect from our playback to our capture ports until 0.5 s
    has come through."""
    from emacap.devices.audio import AudioCapture

    player = Player()
    with AudioCapture("system", RATE, channels=2, blocksize=BLOCK) as cap:
        player.stream.start()
        try:
            outs, ins = _jack_ports()
            assert len(outs) == 2 and len(ins) == 2, (outs, ins)
            for o, i in zip(outs, ins, strict=True):
                subprocess.run(["jack_connect", o, i], check=True)
            blocks = _collect_heard(cap, RATE // 2)
        finally:
            player.stream.stop()
            player.stream.close()
    return cap, blocks


def test_loopback_is_sample_exact_with_a_constant_delay():
    # The dummy driver runs without real-time priority: on a loaded machine JACK may
    # xrun, which PortAudio reports as an input overflow (and the samples then no
    # longer line up). Such a run is flagged, not hidden; it is retried, and the
    # exactness checks below run on a run without one.
    for _ in range(6):
        cap, blocks = _loopback_capture()
        if not any(b.overflow for b in blocks):
            break
        assert cap.stats.overflows + cap.stats.queue_overflows > 0  # a flag is always counted
    else:
        # beside four busy loops on 2 cores every run may xrun; each was flagged (above)
        pytest.skip("JACK's dummy driver overflowed in 6 runs of 0.5 s: too loaded to check "
                    "exactness (every overflow was flagged)")  # fmt: skip
    starts = np.array([b.first_sample for b in blocks])
    ends = np.array([b.end_sample for b in blocks])
    np.testing.assert_array_equal(starts[1:], ends[:-1])  # the count has no holes
    assert starts[0] == 0 and not any(b.overflow for b in blocks)
    assert cap.stats.overflows == 0 and cap.stats.queue_overflows == 0
    x = np.concatenate([b.samples for b in blocks])
    heard = np.flatnonzero((x != 0).all(axis=1))  # both channels connected (one jack_connect each)
    assert heard.size > RATE // 4, "the loopback connection carried nothing"
    first = int(heard[0])
    assert (x[first:] != 0).all()  # once connected, every sample arrives
    played = _decode(x[first:])
    delay = first - int(played[0])  # capture index - playback index of the same sample
    np.testing.assert_array_equal(played, np.arange(len(played)) + played[0])
    np.testing.assert_array_equal(x[first:], _code(np.arange(first - delay, len(x) - delay)))
    # ADC times come from the stream's clock: present and never going back. With the
    # dummy driver they jitter by milliseconds (docs/devices.md): the count is what to trust.
    adc = np.array([b.adc_time for b in blocks])
    assert np.isfinite(adc).all() and (np.diff(adc) >= 0).all()


def test_a_stalled_reader_loses_whole_blocks_and_says_so():
    from emacap.devices.audio import AudioCapture

    cap = AudioCapture("system", RATE, channels=1, blocksize=BLOCK, queue_seconds=0.05)
    with cap:
        deadline = time.monotonic() + 5
        while cap.stats.queue_overflows < 3 and time.monotonic() < deadline:
            threading.Event().wait(0.05)  # the reader is "busy": the queue fills up
        blocks = _collect(cap, 20 * BLOCK)
    assert cap.stats.queue_overflows >= 3
    assert cap.stats.samples_dropped == cap.stats.queue_overflows * BLOCK
    holes = [i for i in range(1, len(blocks)) if blocks[i].first_sample != blocks[i - 1].end_sample]
    assert holes, "dropped blocks must show as a jump in first_sample"
    assert all(blocks[i].overflow for i in holes)
    assert blocks[0].n_channels == 1


def test_stopped_capture_drains_then_reports_the_end():
    from emacap.devices.audio import AudioCapture
    from emacap.errors import DeviceError, DeviceTimeoutError

    cap = AudioCapture(None, RATE, channels=2, blocksize=BLOCK)  # None: the default input
    with cap:
        assert cap.device_info["default_input"] and cap.latency_s >= 0
        first = cap.read(timeout=2.0)
    assert first is not None and first.first_sample == 0 and first.n_channels == 2
    queued = 0
    while cap.read(timeout=0) is not None:  # what was queued before stop stays readable
        queued += 1
    with pytest.raises(DeviceTimeoutError, match="stopped"):
        cap.read(timeout=None)
    with pytest.raises(DeviceError, match="not running"):
        _ = cap.latency_s
    assert cap.stats.blocks == 1 + queued
