"""Observation builder, objective, NumPy policy runtime, cascade and shield logic, and the agent and selector nodes."""
