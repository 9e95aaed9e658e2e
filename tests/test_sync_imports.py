"""``emacap sync check`` loads only what it uses: no scipy (its import is most of the run).

And the numpy MAD that replaces scipy's on that path gives scipy's result bit for bit.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.stats import median_abs_deviation as scipy_mad
from synthetic import AUDIO_RATE, RATE, make_trial

from emacap.formats import write_pos, write_wav
from emacap.lazy_scipy import median_abs_deviation
from emacap.sync.robust import from_zero

_RUN_CHECK = """
import json, sys
from emacap.cli.main import main
status = main(["sync", "check", "--pos", sys.argv[1], "--wav", sys.argv[2], "--json"])
print(json.dumps({"status": status, "scipy": sorted(m for m in sys.modules if m.startswith("scipy"))}),
      file=sys.stderr)
"""


def test_sync_check_imports_no_scipy(tmp_path):
    tr = make_trial(12.0, offset_s=0.2, drift_ppm=80.0)
    pos, wav = tmp_path / "t.pos", tmp_path / "t.wav"
    write_pos(pos, tr.frames, RATE)
    write_wav(wav, tr.audio, AUDIO_RATE, subtype="PCM_24")
    run = subprocess.run([sys.executable, "-c", _RUN_CHECK, str(pos), str(wav)],
                         capture_output=True, text=True, timeout=120)
    report = json.loads(run.stderr.strip().splitlines()[-1])
    assert report["status"] == 0
    assert json.loads(run.stdout)["model"]["method"] == "pulses"
    assert report["scipy"] == []


_FLOATS = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@settings(max_examples=200, deadline=None)
@given(
    x=st.one_of(
        hnp.arrays(np.float64, st.integers(1, 300), elements=_FLOATS),
        hnp.arrays(np.float32, st.integers(1, 300), elements=_FLOATS),
        hnp.arrays(np.int64, st.integers(1, 300), elements=st.integers(-1000, 1000)),
    ),
    center=st.sampled_from([None, from_zero, np.mean]),
    scale=st.sampled_from([1.0, "normal", "Normal", 2.5]),
)
def test_mad_is_scipys_bit_for_bit(x, center, scale):
    want = scipy_mad(x, center=center, scale=scale)
    got = median_abs_deviation(x, center=center, scale=scale)
    assert type(got) is type(want)
    assert np.asarray(got).dtype == np.asarray(want).dtype
    assert np.array_equal(got, want, equal_nan=True)


def test_mad_leaves_the_rest_to_scipy():
    x = np.array([[1.0, 2.0, 9.0], [4.0, np.nan, 6.0]])
    assert np.array_equal(median_abs_deviation(x, scale="normal"), scipy_mad(x, scale="normal"),
                          equal_nan=True)
    assert np.isnan(median_abs_deviation(np.array([1.0, np.nan])))
    assert np.array_equal(median_abs_deviation(x, axis=None), scipy_mad(x, axis=None),
                          equal_nan=True)
