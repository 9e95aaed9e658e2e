"""Viewer: live and replay plots with pyqtgraph."""
