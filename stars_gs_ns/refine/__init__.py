"""Boundary refinement: each pair of neighbouring regions retrains its overlap band together."""
