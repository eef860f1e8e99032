"""Non-rigid deformation MLP of PICA Eq. 7: Delta p = f_part(p, t), one per layer."""
from __future__ import annotations

import torch
from torch import nn


def positional_encoding(p: torch.Tensor, freqs: int, scale: float = 1.0) -> torch.Tensor:
    """(N,3) -> (N, 3 + 6 freqs): p and sin/cos of 2^k pi p / scale, k < freqs."""
    out = [p]
    for k in range(freqs):
        a = (2.0 ** k) * torch.pi * p / scale
        out += [torch.sin(a), torch.cos(a)]
    return torch.cat(out, 1)


class DeformMLP(nn.Module):
    """Offset (N,3) m of canonical points p (N,3) m at frame t (int).

    Input: positional encoding of p (``freqs`` octaves over ``scale`` m) and a learned
    per-frame embedding of width ``embed``; ``depth`` hidden layers of ``width``. The last
    layer starts at zero so the avatar starts at the template."""

    def __init__(self, frames: int, embed: int = 16, width: int = 64, depth: int = 3, freqs: int = 4,
                 scale: float = 2.0):
        super().__init__()
        self.freqs, self.scale = freqs, scale
        self.embedding = nn.Embedding(frames, embed)
        nn.init.normal_(self.embedding.weight, std=0.1)
        layers, d = [], 3 + 6 * freqs + embed
        for _ in range(depth):
            layers += [nn.Linear(d, width), nn.SiLU()]
            d = width
        self.hidden = nn.Sequential(*layers)
        self.out = nn.Linear(d, 3)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, p: torch.Tensor, t: int) -> torch.Tensor:
        """Offsets (N,3) m for canonical points p (N,3) m at frame index t."""
        e = self.embedding.weight[t].expand(p.shape[0], -1)
        return self.out(self.hidden(torch.cat([positional_encoding(p, self.freqs, self.scale), e], 1)))
