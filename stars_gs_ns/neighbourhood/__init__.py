"""Neighbourhood-aware Gaussian organization (STARS-GS step 6): graph, losses, update modulation."""
