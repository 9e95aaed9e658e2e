"""Simulators: a deterministic software articulograph with ground truth and fault injection.

``EmaSimulator(SimConfig(...))`` streams frames and audio block by block;
``simulate_trial`` makes one whole trial. See ``docs/simulator.md`` for the
model, the clock convention and the faults.
"""

from .config import ClockJump, FaultConfig, LooseSensor, SimConfig
from .engine import EmaSimulator, GroundTruth, simulate_trial
from .faults import FaultEvent, corrupt_bytes

__all__ = [
    "SimConfig",
    "FaultConfig",
    "LooseSensor",
    "ClockJump",
    "EmaSimulator",
    "GroundTruth",
    "simulate_trial",
    "FaultEvent",
    "corrupt_bytes",
]
