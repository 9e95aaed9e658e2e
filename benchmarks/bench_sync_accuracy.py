"""Sync accuracy against the simulator's ground truth.

``python -m benchmarks bench_sync_accuracy`` (or ``python -m benchmarks.bench_sync_accuracy
[--minutes 10] [--trials 4]``) simulates trials of ``--minutes`` with clock drift
±200 ppm (two at the extremes, the rest random), Gaussian noise on the sync
channel (σ 0.01–0.05 full scale) and a random start offset (audio starts
0–0.45 s before the first frame), then fits the clock model

* from the sync pulses, as for a ``.pos``/``.wav`` pair (no host times);
* from host time only, with host stamps of 2 ms jitter (standard deviation)
  on both streams, Gaussian and exponential, with audio blocks of 10 ms.

It prints the alignment error of every frame against the simulator's exact
audio position, the wall and CPU time of each fit, and at the end the run's
wall and CPU time and peak memory (resident set). The baselines: measured in the same run, the raw host stamps
without regression (each frame's stamp looked up in the audio blocks' stamps,
as a naive recorder would); quoted, LSL's published synchronization precision
(below 1 ms; about ±0.2 ms measured, Kothe et al. 2024). Goals from the issue:
pulses RMS ≤ 0.1 sample, max ≤ 0.5 sample, drift within 0.5 ppm; host time
RMS ≤ 1 ms. Exit status 1 if a goal is missed.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from dataclasses import dataclass

import numpy as np

from emacap.simulators.config import SimConfig
from emacap.simulators.engine import simulate_trial
from emacap.sync import HostStamps, synchronize

#: LSL's published precision: "sub-millisecond", empirically about ±0.2 ms.
LSL_BOUND_MS = 1.0
LSL_EMPIRICAL_MS = 0.2
BLOCK = 480  # audio samples per host-stamped block (10 ms at 48 kHz)
JITTER_S = 0.002


@dataclass
class Row:
    label: str
    rms: float
    max: float
    drift_err_ppm: float
    wall_s: float
    cpu_s: float


def _host_clock(t_audio: np.ndarray, delay: np.ndarray) -> np.ndarray:
    """Host monotonic ns of events at audio time ``t_audio`` s, received ``delay`` s late."""
    # the host clock has its own rate (35 ppm) and epoch
    return 7_000_000_000_000 + np.round((t_audio * (1 + 35e-6) + delay) * 1e9).astype(np.int64)


def _delays(rng: np.random.Generator, n: int, kind: str) -> np.ndarray:
    if kind == "gauss":
        return 0.010 + rng.normal(0.0, JITTER_S, n)
    return 0.001 + rng.exponential(JITTER_S, n)  # exponential: standard deviation = scale


class _Timer:
    """Wall and CPU (this process) seconds of a ``with`` block."""

    def __enter__(self) -> _Timer:
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall_s = time.perf_counter() - self._wall
        self.cpu_s = time.process_time() - self._cpu


def _peak_rss_mb() -> float:
    """Peak resident set of this process so far, MB (Linux: ru_maxrss in KiB)."""
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / (1024 * 1024) if sys.platform == "darwin" else kib / 1024


def main(argv: list[str]) -> int:
    wall0, cpu0 = time.perf_counter(), time.process_time()
    ap = argparse.ArgumentParser(prog="bench_sync_accuracy")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--trials", type=int, default=4)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(2024)
    seconds = args.minutes * 60.0
    rows: list[Row] = []
    pulses_ok = host_ok = True
    print(f"{args.trials} trials of {args.minutes:g} min, 250 Hz EMA, 48 kHz audio")
    print(
        f"{'trial':60s} {'RMS':>12s} {'max':>12s} {'drift err':>10s} {'wall s':>6s} {'CPU s':>6s}"
    )
    for i in range(args.trials):
        drift = [200.0, -200.0][i] if i < 2 else float(rng.uniform(-200, 200))
        offset = float(rng.uniform(0.0, 0.45))
        noise = [0.01, 0.05, 0.02, 0.03][i % 4]
        cfg = SimConfig(
            seed=i,
            clock_offset_s=offset,
            clock_drift_ppm=drift,
            sync_noise=noise,
            speech=False,
            head_motion=False,
        )
        rec, truth = simulate_trial(cfg, seconds)
        assert rec.audio is not None
        ar, fr = float(cfg.audio_rate_hz), float(cfg.rate_hz)
        tag = f"#{i} drift {drift:+7.1f} ppm, start {offset:.3f} s"

        with _Timer() as fit:
            res = synchronize(rec.frames, rec.audio, frame_rate_hz=fr, audio_rate_hz=ar)
        e = res.model.position(truth.seq) - truth.audio_position
        row = Row(
            f"{tag}, pulses σ{noise:g}",
            float(np.sqrt(np.mean(e**2))),
            float(np.abs(e).max()),
            abs(res.quality.drift_ppm - drift),
            fit.wall_s,
            fit.cpu_s,
        )
        rows.append(row)
        pulses_ok &= row.rms <= 0.1 and row.max <= 0.5 and row.drift_err_ppm <= 0.5
        print(
            f"{row.label:60s} {row.rms:8.4f} smp {row.max:8.4f} smp "
            f"{row.drift_err_ppm:7.3f} ppm {fit.wall_s:6.2f} {fit.cpu_s:6.2f}"
        )

        n_audio = len(rec.audio)
        ends = np.arange(BLOCK, n_audio + 1, BLOCK, dtype=np.float64)
        # the last case adds 1 ms of constant transport latency to the EMA stream only:
        # what host time cannot observe (reported, not a goal)
        for kind, extra in (("gauss", 0.0), ("exp", 0.0), ("exp", 0.001)):
            frames = rec.frames.copy()
            frames.host_time_ns = _host_clock(
                truth.audio_position / ar, _delays(rng, len(frames), kind) + extra
            )
            stamps = HostStamps(
                ends, _host_clock(ends / ar, _delays(rng, len(ends), kind)), np.zeros(0, np.int64)
            )
            with _Timer() as fit:
                res_h = synchronize(
                    frames,
                    rec.audio,
                    frame_rate_hz=fr,
                    audio_rate_hz=ar,
                    sync_channel=None,
                    audio_stamps=stamps,
                )
            eh = (res_h.model.position(truth.seq) - truth.audio_position) / ar * 1e3
            row = Row(
                f"{tag}, host {kind} 2 ms" + (" +1 ms EMA*" if extra else ""),
                float(np.sqrt(np.mean(eh**2))),
                float(np.abs(eh).max()),
                abs(res_h.quality.drift_ppm - drift),
                fit.wall_s,
                fit.cpu_s,
            )
            if not extra:
                rows.append(row)
                host_ok &= row.rms <= 1.0
            # baseline: raw stamps, each frame's looked up in the audio blocks' stamps
            # (only frames inside the audio: np.interp would clamp the others)
            inside = truth.audio_position < n_audio - BLOCK
            order = np.argsort(stamps.host_ns)
            raw = np.interp(
                frames.host_time_ns[inside].astype(np.float64),
                stamps.host_ns[order].astype(np.float64),
                ends[order],
            )
            eb = (raw - truth.audio_position[inside]) / ar * 1e3
            rms_b = float(np.sqrt(np.mean(eb**2)))
            print(
                f"{row.label:60s} {row.rms:8.4f} ms  {row.max:8.4f} ms  "
                f"{row.drift_err_ppm:7.3f} ppm {fit.wall_s:6.2f} {fit.cpu_s:6.2f}   "
                f"(raw stamps: RMS {rms_b:.3f} ms, {rms_b / row.rms:.0f}x worse; "
                f"reported expected error {res_h.quality.expected_rms_us / 1e3:.2f} ms)"
            )

    pr = [r for r in rows if "pulses" in r.label]
    hr = [r for r in rows if "host" in r.label]
    p_rms = max(r.rms for r in pr)
    p_us = p_rms / 48000 * 1e6
    h_rms = max(r.rms for r in hr)
    print()
    print(
        f"pulses   : worst RMS {p_rms:.4f} samples ({p_us:.3f} µs), worst max "
        f"{max(r.max for r in pr):.4f} samples, worst drift error "
        f"{max(r.drift_err_ppm for r in pr):.3f} ppm  "
        f"[goal 0.1 / 0.5 samples, 0.5 ppm: {'met' if pulses_ok else 'MISSED'}]"
    )
    print(f"host time: worst RMS {h_rms:.4f} ms  [goal 1 ms: {'met' if host_ok else 'MISSED'}]")
    print(
        f"LSL published: < {LSL_BOUND_MS:g} ms, empirically ±{LSL_EMPIRICAL_MS:g} ms → "
        f"pulses {LSL_EMPIRICAL_MS * 1e3 / p_us:.0f}x better than LSL's empirical figure, "
        f"host time {h_rms / LSL_EMPIRICAL_MS:.2f}x LSL's empirical figure"
    )
    print(
        "* EMA transport 1 ms slower than the audio's: a constant latency difference "
        "shifts the host-time map by that much and no regression can see it"
    )
    print(
        f"pulse fits: {min(r.wall_s for r in pr):.2f}–{max(r.wall_s for r in pr):.2f} s wall, "
        f"{min(r.cpu_s for r in pr):.2f}–{max(r.cpu_s for r in pr):.2f} s CPU per "
        f"{args.minutes:g}-min trial; host-time fits {max(r.wall_s for r in hr):.2f} s wall, "
        f"{max(r.cpu_s for r in hr):.2f} s CPU at most"
    )
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(
        f"whole run (simulation included): {wall:.1f} s wall, {cpu:.1f} s CPU, "
        f"peak memory {_peak_rss_mb():.0f} MB resident"
    )
    return 0 if pulses_ok and host_ok else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
