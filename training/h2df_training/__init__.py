"""Offline side of h2df: data import, plant fitting, RL training, validation, reports, and the ``h2df`` command."""
