"""Simulators: a deterministic software articulograph with ground truth, fault injection and servers."""
