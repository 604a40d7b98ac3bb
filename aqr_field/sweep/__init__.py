"""Sweeps: a grid of trials (train, detector train, eval, fly) run as Ray tasks, resumable.

``spec`` (the sweep file), ``trials`` (what each kind runs), ``runner`` (Ray, resume),
``results`` (tables and plots).
"""
