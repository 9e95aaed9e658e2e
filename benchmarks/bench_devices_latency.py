"""End-to-end latency of EMA1 frames from the simulated device to the consumer.

``python -m benchmarks bench_devices_latency`` — the simulator serves 16 channels
at 250 Hz over loopback TCP and over a pty; a consumer reads with
``open_device(url).read()`` in another process. A frame's latency is the consumer's
``time.monotonic_ns()`` when ``read`` returns it minus the instant the server
produced it (``Ema1Responder.frame_due_ns``). The baseline is the same path
without emacap: one thread writes a 472-byte record to a socket every 4 ms and
another receives it. Goal: p99 <= 5 ms over loopback.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import numpy as np

from emacap.devices import open_device
from emacap.protocols.ema1 import frame_size

SECONDS = 4.0
WARMUP_NS = 500_000_000  # connecting and the first INFO/START are not steady state
RATE_HZ = 250.0
GOAL_P99_MS = 5.0


_SERVER = f"""
import sys
from emacap.simulators import EmaSimulator, SimConfig
from emacap.simulators.servers import make_server
server = make_server(sys.argv[1], EmaSimulator(SimConfig(seed=1, rate_hz={RATE_HZ!r}, keep_truth=False)))
server.start()
print(server.url, server.responder.start_ns, flush=True)
sys.stdin.read()
server.stop()
"""


def _emacap_latencies(serve: str) -> np.ndarray:
    """Latencies (ms) with the simulator serving ``serve`` from another process."""
    proc = subprocess.Popen([sys.executable, "-c", _SERVER, serve], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdin is not None
    url, start = proc.stdout.readline().split()
    start_ns = int(start)  # CLOCK_MONOTONIC is shared by all processes
    out: list[np.ndarray] = []
    try:
        with open_device(url) as dev:
            end = time.monotonic() + SECONDS
            while time.monotonic() < end:
                block = dev.read(timeout=0.5)
                now = time.monotonic_ns()
                if block is None:
                    continue
                due = start_ns + np.round((block.seq + 1) * 1e9 / RATE_HZ).astype(np.int64)
                if now - start_ns > WARMUP_NS:
                    out.append(now - due)
    finally:
        proc.stdin.close()
        proc.wait(10)
    return np.concatenate(out) / 1e6


def _baseline_latencies() -> np.ndarray:
    """Raw loopback TCP: a timestamped record every 4 ms, received by another thread."""
    size = frame_size(16)
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    n = int(SECONDS * RATE_HZ)

    def sender() -> None:
        conn, _ = listener.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        t0 = time.monotonic_ns()
        for k in range(n):
            due = t0 + int((k + 1) * 1e9 / RATE_HZ)
            time.sleep(max(0.0, (due - time.monotonic_ns()) / 1e9))
            conn.sendall(time.monotonic_ns().to_bytes(8, "little") + bytes(size - 8))
        conn.close()

    t = threading.Thread(target=sender, daemon=True)
    t.start()
    sock = socket.create_connection(("127.0.0.1", port))
    lat, buf = [], b""
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            break
        buf += chunk
        now = time.monotonic_ns()
        while len(buf) >= size:
            lat.append(now - int.from_bytes(buf[:8], "little"))
            buf = buf[size:]
    t.join()
    listener.close()
    sock.close()
    return np.asarray(lat) / 1e6


def _line(label: str, ms: np.ndarray) -> tuple[float, float]:
    p50, p99 = np.percentile(ms, [50, 99])
    print(f"{label:<28} n={ms.size:5d}  p50 {p50:6.3f} ms  p99 {p99:6.3f} ms  max {ms.max():6.2f} ms")
    return float(p50), float(p99)


def main(argv: list[str]) -> int:
    print(f"16 channels at {RATE_HZ:g} Hz, {SECONDS:g} s per run")
    _, base99 = _line("baseline raw TCP socket", _baseline_latencies())
    ok = True
    for label, serve in [("emacap tcp:// (TcpServer)", "tcp://127.0.0.1:0"),
                         ("emacap serial:// (PtyServer)", "pty")]:
        _, p99 = _line(label, _emacap_latencies(serve))
        ok &= p99 <= GOAL_P99_MS
        print(f"{'':<28} p99 ratio to baseline {p99 / base99:.2f}; goal p99 <= "
              f"{GOAL_P99_MS:g} ms: {'met' if p99 <= GOAL_P99_MS else 'MISSED'}")
    return 0 if ok else 1
