"""Differentiable geometry of Gaussians (rotations, normals) shared by the model, the renderers and
the neighbourhood strategy; it imports nothing else of the package, so all of them can import it."""
