"""Plain NumPy reference of each GNG update, written from the thesis text, not from deformjax.gng.

Loops over samples, nodes and neighbours, float64, so it reads like Algorithms 2, 3 and 5 and
Equations 3.1-3.7. A graph is a dict with the GNGState field names (no optax state).
"""

from __future__ import annotations

import math

import numpy as np


def to_dict(state) -> dict:
    return {
        k: np.array(getattr(state, k), dtype=np.float64 if k in ("positions", "errors") else None)
        for k in ("positions", "errors", "node_mask", "adjacency", "ages")
    }


def nearest_two(points, positions, node_mask):
    """Exact s1, s2 per point with np.argmin's first-index tie rule."""
    d = np.linalg.norm(points[:, None, :] - positions[None], axis=-1)
    d[:, ~node_mask] = np.inf
    s1 = np.argmin(d, axis=1)
    d2 = d.copy()
    d2[np.arange(len(points)), s1] = np.inf
    return s1, np.argmin(d2, axis=1), d[np.arange(len(points)), s1]


def quantization_error(positions, node_mask, points, mask):
    """Eq. 3.1."""
    pts = points[mask]
    d = np.linalg.norm(pts[:, None, :] - positions[node_mask][None], axis=-1)
    return float(d.min(axis=1).mean())


def outlier_weight(distance, qe_max, sigma_m):
    """Eq. 3.2-3.3."""
    if sigma_m <= 0:
        return 1.0
    mu = distance - qe_max
    return 1.0 if mu < 0 else math.exp(-mu * mu / (2 * sigma_m * sigma_m))


def adapt_sample(g, xi, eps_b, eps_n, max_age, decay, qe_max, sigma_m, remove_isolated):
    """Algorithm 2 (steps I-VII) for one sample, then Fritzke's decay of every error by d."""
    x, e, mask, adj, age = g["positions"], g["errors"], g["node_mask"], g["adjacency"], g["ages"]
    m = len(mask)
    dist = [np.linalg.norm(x[i] - xi) if mask[i] else np.inf for i in range(m)]
    s1 = int(np.argmin(dist))
    rest = list(dist)
    rest[s1] = np.inf
    s2 = int(np.argmin(rest))
    e[s1] += dist[s1] ** 2  # II
    w = outlier_weight(dist[s1], qe_max, sigma_m)
    old = x[s1].copy()
    x[s1] = old + w * eps_b * (xi - old)  # III (Eq. 3.4)
    for n in range(m):  # IV
        if adj[s1, n]:
            x[n] = x[n] + eps_n * (xi - x[n])
    adj[s1, s2] = adj[s2, s1] = True  # V
    age[s1, s2] = age[s2, s1] = 0
    removed = []
    for n in range(m):
        if adj[s1, n]:
            age[s1, n] += 1  # VI
            age[n, s1] = age[s1, n]
            if age[s1, n] > max_age:  # VII
                adj[s1, n] = adj[n, s1] = False
                age[s1, n] = age[n, s1] = 0
                removed.append(n)
    if remove_isolated:
        for n in removed:
            if not adj[n].any():
                mask[n] = False
                e[n] = 0.0
    e *= decay
    return g


def grow_one(g, alpha):
    """Algorithm 3: f1 = max error, f2 = its max-error neighbour, p at their midpoint."""
    x, e, mask, adj, age = g["positions"], g["errors"], g["node_mask"], g["adjacency"], g["ages"]
    active = np.flatnonzero(mask)
    f1 = int(active[np.argmax(e[active])])
    nbrs = np.flatnonzero(adj[f1])
    free = np.flatnonzero(~mask)
    if len(nbrs) == 0 or len(free) == 0:
        return g, len(free) == 0
    f2 = int(nbrs[np.argmax(e[nbrs])])
    p = int(free[0])
    x[p] = 0.5 * (x[f1] + x[f2])
    mask[p] = True
    adj[f1, f2] = adj[f2, f1] = False
    age[f1, f2] = age[f2, f1] = 0
    for q in (f1, f2):
        adj[q, p] = adj[p, q] = True
        age[q, p] = age[p, q] = 0
    e[f1] *= alpha
    e[f2] *= alpha
    e[p] = 0.0
    return g, False


def batch_update(
    g,
    points,
    mask,
    s1,
    s2,
    d1,
    eps_b,
    eps_n,
    max_age,
    qe_max,
    sigma_m,
    remove_isolated,
    step_size=1.0,
):
    """Algorithm 5's ADAPTATION: Eq. 3.5-3.7 (times ``step_size``) and the batched edge rules.

    Closest term: (1/N_i) sum_{P_i} w (xi - x_i). Neighbour term: mean over i's neighbours j with
    N_j > 0 of mean_{P_j} (xi - x_i). Edge ages += N_i + N_j, then this batch's s1-s2 edges are set
    to age 0, then edges older than a_max are removed. Errors = this batch's squared-distance sums.
    """
    x, nm, adj, age = g["positions"], g["node_mask"], g["adjacency"], g["ages"]
    m = len(nm)
    members = {i: [k for k in range(len(points)) if mask[k] and s1[k] == i] for i in range(m)}
    new_x = x.copy()
    for i in range(m):
        if not nm[i]:
            continue
        closest = np.zeros(x.shape[1])
        if members[i]:
            for k in members[i]:
                closest += outlier_weight(d1[k], qe_max, sigma_m) * (points[k] - x[i])
            closest /= len(members[i])
        neighbour = np.zeros(x.shape[1])
        js = [j for j in range(m) if adj[i, j] and members[j]]
        for j in js:
            neighbour += np.mean([points[k] - x[i] for k in members[j]], axis=0)
        if js:
            neighbour /= len(js)
        new_x[i] = x[i] + step_size * (eps_b * closest + eps_n * neighbour)
    counts = np.array([len(members[i]) for i in range(m)])
    new_age = np.where(adj, age + counts[:, None] + counts[None, :], 0)
    new_adj = adj.copy()
    for k in range(len(points)):
        if mask[k] and s1[k] != s2[k]:
            a, b = s1[k], s2[k]
            new_adj[a, b] = new_adj[b, a] = True
            new_age[a, b] = new_age[b, a] = 0
    old = new_adj & (new_age > max_age)
    new_adj[old] = False
    new_age[~new_adj] = 0
    errors = np.array([sum(d1[k] ** 2 for k in members[i]) for i in range(m)])
    new_mask = nm.copy()
    if remove_isolated:
        for i in range(m):
            if nm[i] and not new_adj[i].any():
                new_mask[i] = False
                errors[i] = 0.0
    return {
        "positions": new_x,
        "errors": np.where(nm, errors, 0.0),
        "node_mask": new_mask,
        "adjacency": new_adj,
        "ages": new_age,
    }
