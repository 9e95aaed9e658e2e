"""Acquisition: the session manager and crash-safe trial storage."""
