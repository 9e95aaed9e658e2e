"""Sync: map EMA frames (seq) onto audio sample positions, from sync pulses or host timestamps."""
