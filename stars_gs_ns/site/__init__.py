"""`stars-gs train`: the whole chain (partition, regions, boundary refinement, merge, mesh) over a
site, with a plan, a resumable manifest and local or Ray executors."""
