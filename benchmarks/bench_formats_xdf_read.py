"""Read a 2-minute XDF recording (16 sensors at 250 Hz, stereo 48 kHz float32 audio, 112 MB).

Subject: :func:`emacap.formats.xdf.read_xdf` (the MoCap stream as a recording,
with its audio). Baseline: ``pyxdf.load_xdf`` of the same two streams with the
same options (clock sync, no dejitter), in the same run: pyxdf parses every
sample in a Python loop, which emacap's reader replaces by a vectorized parse of
each Samples chunk. Best of ``--repeat`` runs each, alternating. Goal: ratio ≤ 0.25.

The file is written as LabRecorder writes one: chunks of 0.5 s per stream, a
stamp on a chunk's first sample and on every 1000th (``--stamp-every``; the rest
deduced from the nominal rate, as LabRecorder leaves out stamps within tolerance
of the grid),
clock offsets every 5 s, boundary chunks every 10 s, footers last.

Run: ``.venv/bin/python -m benchmarks bench_formats_xdf_read`` (or
``python benchmarks/bench_formats_xdf_read.py [--seconds S] [--repeat R]``).
The file is generated in a temporary folder and deleted afterwards.
"""

from __future__ import annotations

import argparse
import struct
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

SENSORS = 16
EMA_HZ = 250.0
AUDIO_HZ = 48000.0
CHUNK_S = 0.5
_BOUNDARY = bytes([0x43, 0xA5, 0x46, 0xDC, 0xCB, 0xF5, 0x41, 0x0F,
                   0xB3, 0x0E, 0xD5, 0x46, 0x73, 0x83, 0xCB, 0xE4])  # fmt: skip


def _varlen(n: int) -> bytes:
    return struct.pack("<BB", 1, n) if n < 0x100 else struct.pack("<BI", 4, n)


def _chunk(tag: int, content: bytes) -> bytes:
    return _varlen(len(content) + 2) + struct.pack("<H", tag) + content


def _header(sid: int, name: str, kind: str, n: int, rate: float) -> bytes:
    xml = (f'<?xml version="1.0"?><info><name>{name}</name><type>{kind}</type>'
           f"<channel_count>{n}</channel_count><nominal_srate>{rate!r}</nominal_srate>"
           f"<channel_format>float32</channel_format><uid>bench-{sid}</uid><desc/></info>")  # fmt: skip
    return _chunk(2, struct.pack("<I", sid) + xml.encode())


def _samples(sid: int, values: np.ndarray, t0: float, rate: float, every: int) -> bytes:
    """One Samples chunk, vectorized: stamps on the first and every ``every``-th sample."""
    n, ch = values.shape
    stamped = np.zeros(n, bool)
    stamped[::every] = True
    sizes = 1 + 8 * stamped + 4 * ch
    out = np.zeros(int(sizes.sum()), np.uint8)
    at = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    out[at] = 8 * stamped
    stamps = t0 + np.arange(n) / rate
    for k in np.flatnonzero(stamped):
        out[at[k] + 1 : at[k] + 9] = np.frombuffer(struct.pack("<d", stamps[k]), np.uint8)
    body = values.astype("<f4").view(np.uint8).reshape(n, 4 * ch)
    cols = (at + 1 + 8 * stamped)[:, None] + np.arange(4 * ch)
    out[cols] = body
    return _chunk(3, struct.pack("<I", sid) + _varlen(n) + out.tobytes())


def write_file(path: Path, seconds: float, every: int = 1000) -> None:
    rng = np.random.default_rng(0)
    with open(path, "wb") as f:
        f.write(b"XDF:" + _chunk(1, b'<?xml version="1.0"?><info><version>1.0</version></info>'))
        f.write(_header(1, "EMA", "MoCap", SENSORS * 7, EMA_HZ))
        f.write(_header(2, "Audio", "Audio", 2, AUDIO_HZ))
        for i in range(int(round(seconds / CHUNK_S))):
            t = 100.0 + i * CHUNK_S
            ema = rng.normal(0, 20, (int(EMA_HZ * CHUNK_S), SENSORS * 7)).astype(np.float32)
            f.write(_samples(1, ema, t, EMA_HZ, every))
            audio = rng.uniform(-0.5, 0.5, (int(AUDIO_HZ * CHUNK_S), 2)).astype(np.float32)
            f.write(_samples(2, audio, t, AUDIO_HZ, every))
            if i % int(5 / CHUNK_S) == 0:
                for sid in (1, 2):
                    f.write(_chunk(4, struct.pack("<Idd", sid, t, 1e-4)))
            if i % int(10 / CHUNK_S) == 0:
                f.write(_chunk(5, _BOUNDARY))
        for sid in (1, 2):
            f.write(_chunk(6, struct.pack("<I", sid) + b'<?xml version="1.0"?><info></info>'))


def _seconds(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--stamp-every", type=int, default=1000,
                    help="write every N-th sample's stamp (1: all; default 1000)")
    args = ap.parse_args(argv)
    import pyxdf

    from emacap.formats.xdf import read_xdf

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.xdf"
        write_file(path, args.seconds, args.stamp_every)
        mb = path.stat().st_size / 1e6
        ours = theirs = float("inf")
        for _ in range(args.repeat):  # alternating, so both see the same machine
            ours = min(ours, _seconds(lambda: read_xdf(path)))
            theirs = min(theirs, _seconds(lambda: pyxdf.load_xdf(
                str(path), select_streams=[1, 2], dejitter_timestamps=False)))  # fmt: skip
    ratio = ours / theirs
    print(f"{args.seconds:g} s file, {mb:.0f} MB, a stamp on every {args.stamp_every}th sample")
    print(f"emacap read_xdf:              {ours:.2f} s")
    print(f"pyxdf.load_xdf (same streams): {theirs:.2f} s")
    ok = ratio <= 0.25
    print(f"ratio {ratio:.3f} (goal <= 0.25): {'ok' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
