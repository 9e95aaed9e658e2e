"""Calibration: filtering, head correction, occlusal (biteplate) frame, palate trace and sensor QA."""
