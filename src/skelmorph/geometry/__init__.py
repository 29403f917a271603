"""Small, tested geometric kernels (closest points, rigid fits, rotations)."""
