"""Neighbourhood-aware Gaussian organization (docs/method.md): graph, losses, update modulation."""
