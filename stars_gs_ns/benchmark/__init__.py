"""`stars-gs benchmark`: the paper's comparisons (Table 7 ablations and baselines) on scenes with
ground truth, resumable cell by cell."""
