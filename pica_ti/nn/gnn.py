"""Encode-process-decode graph network (MeshGraphNets / HOOD style) sized for a CPU.

Encoders lift node, per-level edge and body-edge features to ``latent`` channels. Each of
``steps`` processor blocks (no weights shared across blocks) updates every level's edges,
``e <- e + MLP([e, h_sender, h_receiver])``, then the body edges, ``b <- b + MLP([b, h])``
(one edge per cloth vertex, masked where no body point is within reach), then the nodes,
``h <- h + MLP([h, sum_l sum_in e_l, b])``, with a separate sum per level. The decoder gives
a per-vertex acceleration in units of VEL_SCALE metres per frame^2.

The first layer of an edge MLP is split as ``W_e e + (W_s h)[s] + (W_r h)[r]``: the node
projections are computed once per node instead of once per edge, which cuts that layer's
cost about threefold on a triangle mesh (6 directed edges per vertex).

Inference (no autograd) can sum messages with a sparse CSR matrix per level (see
:func:`aggregation_matrix`), much faster than ``index_add_``; its backward is slower than
``index_add_``'s, so training keeps ``index_add_``. Rows are gathered with ``index_select``,
faster than advanced indexing (NOTES.md has the timings).
"""
from __future__ import annotations

import torch
from torch import nn


def mlp(n_in: int, width: int, n_out: int, norm: bool = True) -> nn.Sequential:
    """Linear -> ReLU -> Linear (-> LayerNorm)."""
    layers = [nn.Linear(n_in, width), nn.ReLU(), nn.Linear(width, n_out)]
    if norm:
        layers.append(nn.LayerNorm(n_out))
    return nn.Sequential(*layers)


class EdgeUpdate(nn.Module):
    """e' = e + MLP([e, h_s, h_r]) with the first layer factored per node."""

    def __init__(self, latent: int):
        super().__init__()
        self.we = nn.Linear(latent, latent)
        self.ws = nn.Linear(latent, latent, bias=False)
        self.wr = nn.Linear(latent, latent, bias=False)
        self.out = nn.Sequential(nn.ReLU(), nn.Linear(latent, latent), nn.LayerNorm(latent))

    def forward(self, e, h, s, r):
        return e + self.out(self.we(e) + self.ws(h).index_select(0, s) + self.wr(h).index_select(0, r))

    def infer(self, e, h, s, r):
        """forward without autograd and with fewer passes over the (E, latent) arrays: the
        first layer's bias joins the per-node sender projection, the edge term and the
        residual are added in place (same sums, another order)."""
        z = torch.addmm(self.we.bias, h, self.ws.weight.t()).index_select(0, s)
        z.add_(self.wr(h).index_select(0, r))
        z.addmm_(e, self.we.weight.t())
        z.relu_()
        lin, ln = self.out[1], self.out[2]
        y = torch.nn.functional.layer_norm(torch.addmm(lin.bias, z, lin.weight.t()), ln.normalized_shape,
                                           ln.weight, ln.bias, ln.eps)
        return y.add_(e)


def aggregation_matrix(receivers: torch.Tensor, num_nodes: int, dtype=torch.float32) -> torch.Tensor:
    """Sparse CSR (num_nodes, E) matrix A with A[r_k, k] = 1, so ``A @ e`` sums edge rows e
    (E,F) of ``dtype`` per receiver as ``index_add_`` does (receivers (E,) long in
    [0, num_nodes))."""
    import warnings

    receivers = receivers.long()
    order = torch.argsort(receivers, stable=True)
    crow = torch.zeros(num_nodes + 1, dtype=torch.long)
    crow[1:] = torch.cumsum(torch.bincount(receivers, minlength=num_nodes), 0)
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, order, torch.ones(len(receivers), dtype=dtype), (num_nodes, len(receivers)))


class Block(nn.Module):
    """One message-passing step over all levels and the body edges."""

    def __init__(self, latent: int, levels: int):
        super().__init__()
        self.edges = nn.ModuleList(EdgeUpdate(latent) for _ in range(levels))
        self.body = mlp(2 * latent, latent, latent)
        self.node = mlp((levels + 2) * latent, latent, latent)

    def forward(self, h, es, senders, receivers, b, mask, aggregators=None):
        n = len(h)
        aggs = []
        new_es = []
        fast = aggregators is not None and not torch.is_grad_enabled()
        for k, (upd, e, s, r) in enumerate(zip(self.edges, es, senders, receivers)):
            if len(e) and fast:
                e = upd.infer(e, h, s, r)
                A = aggregators[k]
                agg = (A if A.dtype == e.dtype else A.to(e.dtype)) @ e
            elif len(e):
                e = upd(e, h, s, r)
                agg = torch.zeros(n, e.shape[1], dtype=e.dtype).index_add_(0, r, e)
            else:
                agg = h.new_zeros(n, h.shape[1])
            new_es.append(e)
            aggs.append(agg)
        b = b + self.body(torch.cat([b, h], 1)) * mask
        h = h + self.node(torch.cat([h, *aggs, b], 1))
        return h, new_es, b


class ClothGNN(nn.Module):
    """The network. forward(node (N,Fn), edges [ (E_l,Fe) per level ], senders, receivers
    [(E_l,) long per level], body (N,Fb), mask (N,1), aggregators=None) -> acceleration (N,3)
    in VEL_SCALE units. aggregators: per level :func:`aggregation_matrix` of its receivers,
    used when autograd is off (the stepper builds them once per garment).

    A graph with fewer levels than ``levels`` passes empty edge sets for the missing ones.
    drop: names of :data:`~pica_ti.nn.features.FEATURE_GROUPS` whose input columns are zeroed
    (a feature ablation; kept in ``config``, so a checkpoint runs as it was trained)."""

    def __init__(self, node_in: int, edge_in: int, body_in: int, latent: int = 64, steps: int = 8,
                 levels: int = 3, drop: tuple = ()):
        super().__init__()
        self.config = dict(node_in=node_in, edge_in=edge_in, body_in=body_in, latent=latent, steps=steps,
                           levels=levels)
        self.drop = tuple(drop)
        if self.drop:
            # only an ablation carries the key, so the committed checkpoints' configs and
            # state dicts stay as they are; the masks are rebuilt from it, never saved
            from pica_ti.nn.features import feature_keep

            self.config["drop"] = list(self.drop)
            for kind, keep in feature_keep(self.drop).items():
                self.register_buffer(f"keep_{kind}", keep, persistent=False)
        self.levels = levels
        self.enc_node = mlp(node_in, latent, latent)
        self.enc_edge = nn.ModuleList(mlp(edge_in, latent, latent) for _ in range(levels))
        self.enc_body = mlp(body_in, latent, latent)
        self.blocks = nn.ModuleList(Block(latent, levels) for _ in range(steps))
        self.dec = mlp(latent, latent, 3, norm=False)

    def forward(self, node, edges, senders, receivers, body, mask, aggregators=None):
        if len(edges) > self.levels:
            raise ValueError(f"graph has {len(edges)} levels, the network {self.levels}")
        edges = list(edges) + [node.new_zeros(0, edges[0].shape[1])] * (self.levels - len(edges))
        empty = torch.zeros(0, dtype=torch.long)
        senders = list(senders) + [empty] * (self.levels - len(senders))
        receivers = list(receivers) + [empty] * (self.levels - len(receivers))
        if self.drop:  # an ablation: the dropped feature groups read as zero
            node = node * self.keep_node
            edges = [e * self.keep_edge for e in edges]
            body = body * self.keep_body
        h = self.enc_node(node)
        es = [enc(e) if len(e) else e.new_zeros(0, h.shape[1]) for enc, e in zip(self.enc_edge, edges)]
        b = self.enc_body(body) * mask
        if aggregators is not None:
            aggregators = list(aggregators) + [None] * (self.levels - len(aggregators))
        for blk in self.blocks:
            h, es, b = blk(h, es, senders, receivers, b, mask, aggregators)
        return self.dec(h)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
