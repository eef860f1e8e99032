"""The hierarchical cloth graph of the neural stepper (HOOD-style), built once per garment.

Level 0 is the cloth mesh: every mesh edge in both directions. Level l+1 keeps the level-l
nodes at an even hop distance from a central node and joins kept nodes that are at most two
level-l hops apart, so each level roughly doubles the edge length while its nodes stay a
subset of the cloth vertices (no pooling: a level only adds an edge set). The number of
levels follows from the garment: coarsen until the coarsest level's hop diameter is at most
:data:`TARGET_DIAMETER` (or the network's maximum), so a small garment gets no hierarchy it
does not need.

Body edges are not stored here: they change every step (see :mod:`pica_ti.nn.features`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, shortest_path

from pica_ti.errors import MeshError
from pica_ti.mesh import topology as mesh_ops

TARGET_DIAMETER = 12  # hops: the coarsest level is crossed in a few message-passing steps


@dataclass
class ClothGraph:
    """Directed edge sets per level of one garment.

    senders[l], receivers[l] (E_l,) int64 vertex indices (both directions of each edge);
    diameters[l] hop diameter of level l (estimated by double BFS); nodes[l] the vertex
    indices present at level l."""

    num_vertices: int
    senders: list
    receivers: list
    nodes: list
    diameters: list

    @property
    def num_levels(self) -> int:
        return len(self.senders)


def _adjacency(n: int, und: np.ndarray) -> sp.csr_matrix:
    a = np.concatenate([und[:, 0], und[:, 1]])
    b = np.concatenate([und[:, 1], und[:, 0]])
    return sp.csr_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n))


def _hops_from(A: sp.csr_matrix, src: int) -> np.ndarray:
    return shortest_path(A, unweighted=True, indices=src, directed=False)


def _centre_and_diameter(A: sp.csr_matrix) -> tuple[int, int]:
    """An approximate graph centre (midpoint of a double-BFS diameter path) and the diameter."""
    d0 = _hops_from(A, 0)
    far = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    _, pred = breadth_first_order(A, far, directed=False, return_predecessors=True)
    d1 = _hops_from(A, far)
    other = int(np.argmax(np.where(np.isfinite(d1), d1, -1)))
    path = [other]
    while pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    return path[len(path) // 2], int(d1[other])


def build_graph(faces: np.ndarray, num_vertices: int, max_levels: int = 4,
                target_diameter: int = TARGET_DIAMETER, name: str = "garment") -> ClothGraph:
    """The hierarchy of a cloth mesh with faces (F,3) over ``num_vertices`` vertices.

    At most ``max_levels`` levels (the fine mesh included). MeshError if the mesh is not
    connected (a coarse level would split it and messages could not cross the gap)."""
    faces = np.asarray(faces, np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise MeshError(f"{name}: faces must be a non-empty (F, 3) array, got shape {faces.shape}")
    und = mesh_ops.unique_edges(faces)
    A = _adjacency(num_vertices, und)
    ncomp, _ = connected_components(A, directed=False)
    if ncomp != 1:
        raise MeshError(f"{name}: the cloth mesh has {ncomp} connected components; the neural "
                        f"stepper's graph needs one (split the garment into separate garments)")
    nodes = np.arange(num_vertices)
    senders, receivers, node_sets, diams = [], [], [], []
    level_und = und
    while True:
        centre, diam = _centre_and_diameter(A)
        senders.append(nodes[np.concatenate([level_und[:, 0], level_und[:, 1]])])
        receivers.append(nodes[np.concatenate([level_und[:, 1], level_und[:, 0]])])
        node_sets.append(nodes.copy())
        diams.append(diam)
        if len(senders) >= max_levels or diam <= target_diameter or len(nodes) < 8:
            break
        hops = _hops_from(A, centre)
        keep = np.nonzero(hops % 2 == 0)[0]
        # kept nodes within two hops of each other (A + A^2 restricted to the kept set)
        A2 = (A + A @ A).tocsr()[keep][:, keep].tocoo()
        m = A2.row < A2.col
        level_und = np.stack([A2.row[m], A2.col[m]], 1).astype(np.int64)
        nodes = nodes[keep]
        A = _adjacency(len(keep), level_und)
    return ClothGraph(num_vertices, senders, receivers, node_sets, diams)
