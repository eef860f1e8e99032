"""Taichi kernels only: arrays in, arrays out, no policy. The cloth energy with its gradient,
Hessian and solver loops, the body collider, the splatting rasterizer, strain limiting and the
GNN's edge features."""
