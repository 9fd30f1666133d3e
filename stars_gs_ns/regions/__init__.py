"""Region stage (DESIGN.md steps 5-8): train each partition region, refine the overlap bands of
adjacent pairs, merge the owned Gaussians into one model."""
