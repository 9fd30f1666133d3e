"""Loss terms as pure functions of tensors: the surface terms (L_bin, L_var, L_flat), the masked
photometric loss of regions, 2DGS's terms, and the weight of a scheduled loss at a step."""
