"""Triangle-mesh maths in numpy: topology and validation, isotropic remeshing, and nearest-point
queries (the one closest point on a triangle)."""
