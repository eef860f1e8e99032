"""Pose-dependent colour MLP of PICA Eq. 8-9: c_i = f_color(f_i, theta, h_t, R_i^T d)."""
from __future__ import annotations

import torch
from torch import nn


class ColourMLP(nn.Module):
    """Colours (G,3) in [0,1] of G Gaussians.

    Inputs: per-Gaussian features (G, feat); the body pose theta (J*3,) rad, projected to
    ``pose_dim`` by a linear layer (Animatable Gaussians' pose projection); a learned frame
    embedding h_t (``embed``); the view direction canonicalised by the Gaussian's rotation,
    d' = R_i^T d (G,3) (Eq. 9). The pose and frame terms are the same for every Gaussian, so
    their first-layer contribution is computed once."""

    def __init__(self, feat: int, pose_in: int, frames: int, pose_dim: int = 8, embed: int = 8,
                 width: int = 64):
        super().__init__()
        self.pose_proj = nn.Linear(pose_in, pose_dim)
        nn.init.normal_(self.pose_proj.weight, std=0.01)
        self.embedding = nn.Embedding(frames, embed)
        nn.init.normal_(self.embedding.weight, std=0.1)
        self.first_g = nn.Linear(feat + 3, width)
        self.first_c = nn.Linear(pose_dim + embed, width, bias=False)
        self.rest = nn.Sequential(nn.SiLU(), nn.Linear(width, width), nn.SiLU(), nn.Linear(width, 3))

    def forward(self, feats: torch.Tensor, pose: torch.Tensor, t: int | None, view_dir: torch.Tensor) -> torch.Tensor:
        """Colours (G,3) from feats (G,feat), pose (J,3) rad, frame index t, view_dir (G,3) unit.

        t None: a frame the avatar never saw (a novel motion) gets the mean of the training
        frames' embeddings, the embedding closest to all of them in the least-squares sense."""
        h_t = self.embedding.weight.mean(0) if t is None else self.embedding.weight[t]
        ctx = torch.cat([self.pose_proj(pose.reshape(1, -1).to(feats.dtype)), h_t[None]], 1)
        h = self.first_g(torch.cat([feats, view_dir], 1)) + self.first_c(ctx)
        return torch.sigmoid(self.rest(h))
