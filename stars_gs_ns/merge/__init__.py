"""Merge: which region's Gaussians survive where regions overlap, into one model."""
