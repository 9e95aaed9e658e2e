"""Viewer: pictures of recordings.

``plots.py`` draws static PNG figures (a trial, its sync fit, its QA report) with
matplotlib's Agg API, so no display is needed; ``emacap plot`` is its command
line. The live pyqtgraph viewer comes with the acquisition work.
"""
