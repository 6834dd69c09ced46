"""Signals and bounds, the GRU plant model (NumPy stepping core), the virtual engine, bag replay and the plant node."""
