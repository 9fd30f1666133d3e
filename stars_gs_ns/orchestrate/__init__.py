"""`stars-gs train`: the whole chain (partition, regions, boundary refinement, merge, mesh) with a
resumable manifest and local or Ray executors."""
