"""EMA1 decode throughput (16 channels) against ``np.frombuffer`` of the same bytes.

``python -m benchmarks bench_devices_decode`` — prints frames/s of
:class:`emacap.protocols.ema1.Ema1Decoder` on a clean stream fed whole and in 64 KiB
chunks, and on a stream corrupted at 1e-4 per byte; the baseline is
``np.frombuffer(raw, frame_dtype(16)).copy()`` (reading every record without
checking anything). Goal: >= 200,000 frames/s on one core.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from emacap.model import FrameBlock
from emacap.protocols.ema1 import Ema1Decoder, encode_frames, frame_dtype
from emacap.simulators.faults import corrupt_bytes

N_FRAMES = 100_000
N_CHANNELS = 16
CHUNK = 1 << 16
GOAL_FPS = 200_000


def _best(fn: Callable[[], object], repeat: int = 3) -> float:
    """Fastest of ``repeat`` runs, seconds."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def _decode(data: bytes, chunk: int | None) -> int:
    dec = Ema1Decoder()
    if chunk is None:
        return dec.feed(data).n_frames
    return sum(dec.feed(data[i : i + chunk]).n_frames for i in range(0, len(data), chunk))


def main(argv: list[str]) -> int:
    rng = np.random.default_rng(0)
    data = rng.normal(0, 30, (N_FRAMES, N_CHANNELS, 7)).astype(np.float32)
    raw = encode_frames(FrameBlock.from_pos_array(data, 250.0))
    bad = corrupt_bytes(raw, 1e-4, np.random.default_rng(1))
    dtype = frame_dtype(N_CHANNELS)

    base = _best(lambda: np.frombuffer(raw, dtype).copy())
    base_fps = N_FRAMES / base
    print(f"{N_FRAMES} frames x {N_CHANNELS} channels, {len(raw) / 1e6:.1f} MB")
    print(f"baseline np.frombuffer(...).copy(): {base_fps:12,.0f} frames/s")
    ok = True
    for label, stream, chunk in [("clean, one feed", raw, None), ("clean, 64 KiB feeds", raw, CHUNK),
                                 ("corrupted 1e-4, 64 KiB feeds", bad, CHUNK)]:
        got = _decode(stream, chunk)
        t = _best(lambda s=stream, c=chunk: _decode(s, c))
        fps = N_FRAMES / t
        ok &= fps >= GOAL_FPS
        print(f"Ema1Decoder {label:<30} {fps:12,.0f} frames/s  ({got} decoded)  "
              f"ratio to baseline {fps / base_fps:.3f}  goal {GOAL_FPS:,}: "
              f"{'met' if fps >= GOAL_FPS else 'MISSED'}")
    return 0 if ok else 1
