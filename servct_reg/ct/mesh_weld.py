"""Closing the cracks between a coarse mesh and its full-resolution patches (paper section 2.3).

Along a patch's border every refined coarse vertex is also a full-resolution
vertex, so after welding the gaps are small closed loops of open edges: the
coarse triangles along them are split at the patch's vertices, or the loops
are filled with fans.
"""

from __future__ import annotations

import numpy as np


def _open_edges(t, n_vertices):
    """Directed edges of ``t`` whose reverse is not an edge of ``t``."""
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    n = np.int64(n_vertices)
    return e[~np.isin(e[:, 0] * n + e[:, 1], e[:, 1] * n + e[:, 0])]


def _fan(cycle, existing):
    """Triangles filling a loop whose edges run cycle[k] -> cycle[k+1], reversed; None if no apex works.

    The apex is chosen so that no diagonal is an edge already (that would make
    an edge with three triangles).
    """
    m = len(cycle)
    for apex in range(m):
        others = [cycle[(apex + j) % m] for j in range(2, m - 1)]
        if all(tuple(sorted((cycle[apex], o))) not in existing for o in others):
            existing.update(tuple(sorted((cycle[apex], o))) for o in others)
            return [(cycle[apex], cycle[(k + 1) % m], cycle[k]) for k in range(m) if apex not in (k, (k + 1) % m)]
    return None


def _edge_set(edges, loop_vertices, n_vertices):
    """The undirected edges among ``loop_vertices`` (bool mask) as a set of sorted pairs.

    A fan's diagonals join two vertices of one loop, so only these edges can clash
    with one: the set stays small however large the mesh."""
    mask = np.zeros(n_vertices, bool)
    mask[loop_vertices] = True
    edges = edges[mask[edges[:, 0]] & mask[edges[:, 1]]]
    return set(map(tuple, np.sort(edges, axis=1).tolist()))


def _on_border(v, top):
    return np.any((v <= 1e-9) | (v >= top - 1e-9), axis=-1)


def fill_loops(v, t, patch, top):
    """Fill the open loops left among patch vertices; None if one does not close.

    Edges touching a vertex outside the patches are closed by coarse triangles
    not in ``t``; open edges along the volume's border are the surface leaving
    the scan and stay open.
    """
    e = _open_edges(t, len(v))
    e = e[patch[e[:, 0]] & patch[e[:, 1]]]
    a, b = v[e[:, 0]], v[e[:, 1]]
    e = e[~np.any(((a <= 1e-9) & (b <= 1e-9)) | ((a >= top - 1e-9) & (b >= top - 1e-9)), axis=1)]
    if len(e) == 0:
        return np.zeros((0, 3), np.int64)
    outgoing = {}
    for a, b in e.tolist():
        outgoing.setdefault(a, []).append(b)
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    existing = _edge_set(edges, e.ravel(), len(v))  # every loop runs along the open edges e
    new = []
    for a in sorted(outgoing, key=lambda k: len(outgoing[k])):  # start where loops do not touch
        while outgoing.get(a):
            # Trace one loop. Where two loops touch at a vertex (a patch corner on a grid
            # line), leave it by the edge nearest to where it was entered: the same square.
            prev, cur = a, outgoing[a].pop()
            cycle = [a]
            while cur != a and len(cycle) < 64:
                cycle.append(cur)
                options = outgoing.get(cur)
                if not options:
                    return None
                k = int(np.argmin([np.linalg.norm(v[w] - v[prev]) for w in options])) if len(options) > 1 else 0
                prev, cur = cur, options.pop(k)
            if cur != a or len(cycle) < 3:
                return None
            fan = _fan(cycle, existing)
            if fan is None:
                return None
            new.extend(fan)
    return np.asarray(new, dtype=np.int64).reshape(-1, 3)


def fill_cracks(v, t, n_coarse, top):
    """Close the cracks between coarse triangles and full-resolution patches.

    Along a patch border the coarse triangles' open edges run A -> B -> C ...
    and the patch's open edges run back through the same (welded) vertices,
    ... C -> ... -> B -> p1 ... -> A, with extra full-resolution vertices p
    between them, all in one grid plane, at most a fraction of a voxel off the
    chord A-B. Each such p is moved onto the chord and the coarse triangle
    (A, B, C) is split at them into (q[k], q[k+1], C): the mesh becomes
    conforming, its orientation unchanged. Where the walk does not run
    monotonically along the chord, the loop is filled with a fan instead.

    ``v`` is modified in place. Returns (indices of the triangles of ``t``
    replaced, new triangles).
    """
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    owner = np.tile(np.arange(len(t)), 3)
    third = np.concatenate([t[:, 2], t[:, 0], t[:, 1]])
    coarse = owner < n_coarse
    n = np.int64(len(v))
    is_open = ~np.isin(e[:, 0] * n + e[:, 1], e[:, 1] * n + e[:, 0])
    fine_open = e[is_open & ~coarse]
    pick = is_open & coarse
    coarse_open, coarse_owner, coarse_third = e[pick], owner[pick], third[pick]
    empty = (np.zeros(0, np.int64), np.zeros((0, 3), np.int64))
    if len(fine_open) == 0 or len(coarse_open) == 0:
        return empty
    # Unique successor along the patch's open edges (-1: none, -2: ambiguous).
    nxt = np.full(len(v), -1, np.int64)
    starts, counts = np.unique(fine_open[:, 0], return_counts=True)
    nxt[fine_open[:, 0]] = fine_open[:, 1]
    nxt[starts[counts > 1]] = -2
    shared = np.zeros(len(v), bool)
    shared[coarse_open.ravel()] = True
    border = _on_border(v, top)
    # every loop runs along open edges (coarse A -> B, then the patch's back to A)
    existing = _edge_set(e, np.concatenate([coarse_open.ravel(), fine_open.ravel()]), len(v))
    replaced, new, moved = set(), [], set()
    for (A, B), tri, C in zip(coarse_open.tolist(), coarse_owner.tolist(), coarse_third.tolist()):
        path = [B]
        while len(path) < 64:
            w = int(nxt[path[-1]])
            if w < 0:
                break
            path.append(w)
            if shared[w]:
                break
        if path[-1] != A or len(path) < 3 or (border[A] and border[B]):
            continue
        inner = path[1:-1][::-1]  # from A's side to B's
        chord = v[B] - v[A]
        tk = (v[inner] - v[A]) @ chord / (chord @ chord)
        if tri not in replaced and np.all(np.diff(np.r_[0.0, tk, 1.0]) > 1e-6) and not moved.intersection(inner):
            v[inner] = v[A] + tk[:, None] * chord
            moved.update(inner)
            q = [A] + inner + [B]
            new.extend((q[k], q[k + 1], C) for k in range(len(q) - 1))
            replaced.add(tri)
            continue
        fan = _fan([A] + path[:-1], existing)
        if fan is not None:
            new.extend(fan)
    return np.asarray(sorted(replaced), dtype=np.int64), np.asarray(new, dtype=np.int64).reshape(-1, 3)
