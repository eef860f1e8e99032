"""Differentiable Gaussian splatting for torch (the Taichi kernels wrapped per stage), the
mesh-aligned flat Gaussians of Eq. 4-6, the dense torch reference, and rendering a simulated
sequence."""
