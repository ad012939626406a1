"""The roadmap of :class:`~.fmt_star.FMTStarPlanner`: the neighbour table of its samples.

The samples are drawn once and serve every query (a multi-query roadmap): their
``r_n``-neighbourhoods are a table padded to the largest degree (:func:`neighbour_table`), and
each query searches a copy with its start and goal added (:func:`with_endpoints`), the
relation kept symmetric.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["neighbour_table", "with_endpoints"]


def neighbour_table(samples: np.ndarray, radius: float) -> tuple[Any, np.ndarray, np.ndarray]:
    """``(tree, nbr, ndist)``: a KD-tree of ``samples`` [n, 2], and each sample's neighbours
    within ``radius`` (itself excluded) [n, k] (-1 past its degree) with their distances
    (inf there).

    Example:
        >>> samples = np.array([[0.0, 0.0], [3.0, 4.0], [9.0, 9.0]])
        >>> tree, nbr, ndist = neighbour_table(samples, 6.0)
        >>> nbr.tolist(), ndist.tolist()
        ([[1], [0], [-1]], [[5.0], [5.0], [inf]])
    """
    from scipy.spatial import cKDTree

    n = samples.shape[0]
    tree = cKDTree(samples)
    lists = tree.query_ball_point(samples, radius)
    lists = [[j for j in lst if j != i] for i, lst in enumerate(lists)]
    k = max(len(lst) for lst in lists)
    nbr = np.full((n, k), -1, np.int64)
    for i, lst in enumerate(lists):
        nbr[i, : len(lst)] = lst
    valid = nbr >= 0
    diff = samples[np.where(valid, nbr, 0)] - samples[:, None, :]
    ndist = np.where(valid, np.hypot(diff[..., 0], diff[..., 1]), np.inf)
    return tree, nbr, ndist


def with_endpoints(
    samples: np.ndarray,
    tree: Any,
    nbr: np.ndarray,
    ndist: np.ndarray,
    radius: float,
    start: np.ndarray,
    goal: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(P, nbr, ndist)`` of one query: the points ``samples + [start, goal]`` (nodes ``n``
    and ``n + 1``) and the table of :func:`neighbour_table` with their neighbourhoods added,
    in both directions."""
    n = samples.shape[0]
    S, G = n, n + 1
    P = np.concatenate([samples, start[None], goal[None]])
    r = radius
    ids = [np.asarray(tree.query_ball_point(p, r), np.int64) for p in (start, goal)]
    k = nbr.shape[1]
    width = max(k + 2, len(ids[0]) + 1, len(ids[1]) + 1)
    # the samples' part is fixed: copy it, then add the start's and the goal's entries
    nbr_q = np.full((n + 2, width), -1, np.int64)
    ndist_q = np.full((n + 2, width), np.inf)
    nbr_q[:n, :k] = nbr
    ndist_q[:n, :k] = ndist
    for col, (node, lst) in enumerate(((S, ids[0]), (G, ids[1]))):
        nbr_q[lst, k + col] = node
        d = P[node] - P[lst]
        ndist_q[lst, k + col] = np.hypot(d[:, 0], d[:, 1])
        nbr_q[node, : len(lst)] = lst
        d = P[lst] - P[node]
        ndist_q[node, : len(lst)] = np.hypot(d[:, 0], d[:, 1])
    if np.hypot(*(goal - start)) < r:
        nbr_q[S, len(ids[0])] = G
        nbr_q[G, len(ids[1])] = S
        ndist_q[S, len(ids[0])] = np.hypot(*(P[G] - P[S]))
        ndist_q[G, len(ids[1])] = np.hypot(*(P[S] - P[G]))
    return P, nbr_q, ndist_q
