"""Marching cubes on the step-2 grid, moved onto the full-resolution crossings,
with full-resolution patches around thin structures (paper section 2.3).

The routes are described in :mod:`servct_reg.ct.surface`; this module holds the
meshing itself, in (z, y, x) array coordinates of the field.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .mesh_weld import fill_cracks, fill_loops


def refine_on_grid_lines(verts, f, level, step):
    """Move coarse marching-cubes vertices (array coords) to the fine crossing on their grid line.

    A vertex of step-``step`` marching cubes lies on a coarse grid edge: two of
    its coordinates are multiples of ``step``, the third between two coarse
    samples. The fine samples on that edge are all known, and exactly one fine
    sub-edge has the sign change the coarse edge has (an odd number of sign
    changes, at most one per sub-edge when step is 2). Its linear crossing is
    the vertex full-resolution marching cubes puts on that sub-edge.
    """
    v = verts.astype(np.float64)
    q = v / step
    frac = np.abs(q - np.rint(q))
    axis = np.argmax(frac, axis=1)  # the coordinate off the coarse lattice
    on_lattice = frac[np.arange(len(v)), axis] < 1e-6
    idx = np.rint(v).astype(np.int64)
    a = (np.floor(q[np.arange(len(v)), axis]) * step).astype(np.int64)
    shape = np.asarray(f.shape)
    out = v.copy()
    samples = []
    for j in range(step + 1):
        pos = idx.copy()
        pos[np.arange(len(v)), axis] = np.minimum(a + j, shape[axis] - 1)
        samples.append(f[pos[:, 0], pos[:, 1], pos[:, 2]].astype(np.float64) - level)
    s = np.stack(samples, 1)  # (V, step + 1)
    done = on_lattice.copy()
    for j in range(step):
        s0, s1 = s[:, j], s[:, j + 1]
        cross = ~done & (((s0 >= 0) & (s1 < 0)) | ((s0 < 0) & (s1 >= 0)))
        t = s0[cross] / (s0[cross] - s1[cross])
        out[cross, axis[cross]] = a[cross] + j + t
        done |= cross
    return out


def coarse_misses(f, level, margin_hu: float = 0.0) -> np.ndarray:
    """Voxels of ``f`` the step-2 grid puts on the wrong side of ``level``, where that matters.

    Returns their (z, y, x) positions, (N, 3). Two kinds are found (``f`` has
    odd sizes, so the coarse samples are the even indices):

    - far: a coarse cell (2x2x2 voxels) whose eight corners are on one side
      holds no coarse surface; if it and its 26 neighbours are all like that,
      every voxel in it should be on that side too. Voxels that are not belong
      to a structure (membrane, gap, speck) two voxels or more from any coarse
      surface.
    - thin: a tissue voxel at most three voxels thin along some axis (air
      within two voxels before and after it), beyond the level by more than
      ``margin_hu``, whose smallest coarse element (edge, face or cell) has an
      air corner: coarse marching cubes decides the topology there from the
      corners alone, which is how a thin oblique membrane gets holes and a
      sharp edge gets truncated. Likewise thin air (a narrow gap, the bottom of
      a crevice between organs) that the coarse grid would bridge. Corners of
      thick tissue or air (the other side on one side only) are not found:
      there the step-2 surface is within a fraction of a voxel. The margin (a
      few noise standard deviations) keeps out the one-voxel bumps noise raises
      where the level runs along a voxel layer; voxels the mask moved carry
      values well beyond it.
    """
    inside = f > level
    c = inside[::2, ::2, ::2]
    nz, ny, nx = (n - 1 for n in c.shape)  # coarse cells per axis
    corners = [c[i : nz + i, j : ny + j, k : nx + k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    all_in = np.logical_and.reduce(corners)
    any_in = np.logical_or.reduce(corners)
    del corners
    settled = ~ndimage.binary_dilation(any_in & ~all_in, structure=np.ones((3, 3, 3), bool))
    found = []
    for pz in range(2):  # the voxels of each cell, by parity, without an upsampled copy
        for py in range(2):
            for px in range(2):
                fine = inside[pz : pz + 2 * nz : 2, py : py + 2 * ny : 2, px : px + 2 * nx : 2]
                found.append(np.argwhere(settled & (fine != all_in)) * 2 + (pz, py, px))
    del settled, all_in, any_in

    for tissue_side in (True, False):
        # Thin tissue (air within two voxels either side along an axis), then thin air.
        solid = inside if tissue_side else ~inside
        clear = f > level + margin_hu if tissue_side else f <= level - margin_hu
        thin = np.zeros(inside.shape, bool)
        for axis in range(3):
            n = inside.shape[axis]

            def part(a, axis=axis, n=n):
                sl = [slice(None)] * 3
                sl[axis] = slice(a, n - 4 + a)
                return tuple(sl)

            before = ~solid[part(0)] | ~solid[part(1)]
            after = ~solid[part(3)] | ~solid[part(4)]
            thin[part(2)] |= clear[part(2)] & before & after
        for pz in range(2):
            for py in range(2):
                for px in range(2):
                    if pz == py == px == 0:
                        continue  # coarse samples themselves are never misplaced
                    # Voxels (2a+pz, 2b+py, 2c+px); their coarse element's corners are a+{0,pz}, ...
                    nb = (nz if pz else nz + 1, ny if py else ny + 1, nx if px else nx + 1)
                    all_corners = np.ones(nb, bool)
                    for dz in range(pz + 1):
                        for dy in range(py + 1):
                            for dx in range(px + 1):
                                all_corners &= c[dz : dz + nb[0], dy : dy + nb[1], dx : dx + nb[2]] == tissue_side
                    fine = thin[pz : pz + 2 * nb[0] : 2, py : py + 2 * nb[1] : 2, px : px + 2 * nb[2] : 2]
                    found.append(np.argwhere(fine & ~all_corners) * 2 + (pz, py, px))
    return np.concatenate(found)


#: The hybrid route meshes at full resolution the coarse cells within this many
#: cells of a flagged voxel, and gives up on it beyond this fraction of the cells.
HYBRID_MARGIN_CELLS = 2
HYBRID_MAX_FRACTION = 0.25


def marching_cubes_mesh(f, level, step, mask=None):
    """skimage marching cubes ('descent'), (V, 3) float64 array coords and (F, 3) int64; empty if no surface."""
    from skimage.measure import marching_cubes

    try:
        v, t, _, _ = marching_cubes(f, level, step_size=step, gradient_direction="descent", mask=mask)
    except (RuntimeError, ValueError):  # no crossing of the level (in the mask)
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return v.astype(np.float64), t.astype(np.int64)


def _merge_sample_duplicates(v, *triangle_sets):
    """Make vertices at the same voxel sample one vertex, and drop the triangles that collapse.

    Where the field equals the level at a sample (integer HU at an integer level
    does), marching cubes puts a vertex on every edge from it, all at the sample:
    apart, they leave open edges that no loop closes. The first of each group is
    kept (the patches' vertices come first)."""
    on = np.flatnonzero(np.all(v == np.rint(v), axis=1))
    rep = np.arange(len(v))
    if len(on) > 1:
        _, first, inverse = np.unique(v[on], axis=0, return_index=True, return_inverse=True)
        rep[on] = on[first[inverse.ravel()]]
    out = []
    for t in triangle_sets:
        t = rep[t]
        out.append(t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])])
    return out


def hybrid_mesh(f, level, flags):
    """Step-2 mesh with full-resolution patches around ``flags``, its cracks closed.

    Cubes of marching cubes are picked by mask (skimage processes the cube
    whose upper corner is masked), so the coarse cells and the fine cubes of
    the patches tile the volume. On a patch's border, every refined coarse
    vertex is one of the fine vertices, so the crack between a coarse triangle
    edge and the fine polyline along it is a small closed loop: weld, then fill
    the loops. Returns ((vertices, triangles) or None, fraction of cells at full
    resolution); None when the result is not closed away from the volume's border.
    """
    from scipy.spatial import cKDTree

    cells = tuple((n - 1) // 2 for n in f.shape)
    fine_cells = np.zeros(cells, bool)
    idx = np.minimum(flags // 2, np.asarray(cells) - 1)
    fine_cells[tuple(idx.T)] = True
    fine_cells = ndimage.binary_dilation(fine_cells, np.ones((3, 3, 3), bool), iterations=HYBRID_MARGIN_CELLS)
    fraction = float(fine_cells.mean())
    if fraction > HYBRID_MAX_FRACTION:
        return None, fraction
    nz, ny, nx = cells
    coarse_mask = np.zeros(f.shape, bool)
    coarse_mask[2::2, 2::2, 2::2] = ~fine_cells
    fine_mask = np.zeros(f.shape, bool)
    for pz in (0, 1):
        for py in (0, 1):
            for px in (0, 1):
                fine_mask[1 + pz : 1 + pz + 2 * nz : 2, 1 + py : 1 + py + 2 * ny : 2, 1 + px : 1 + px + 2 * nx : 2] = (
                    fine_cells
                )
    cv, cf = marching_cubes_mesh(f, level, 2, coarse_mask)
    cv = refine_on_grid_lines(cv, f, level, 2)
    fv, ff = marching_cubes_mesh(f, level, 1, fine_mask)
    if len(ff) == 0 or len(cf) == 0:
        return ((cv, cf) if len(ff) == 0 else (fv, ff)), fraction
    # Weld: a coarse vertex on a patch border is a fine vertex (up to float32 rounding).
    dist, nearest = cKDTree(fv).query(cv, distance_upper_bound=1e-4)
    matched = np.isfinite(dist)
    index = np.empty(len(cv), np.int64)
    index[matched] = nearest[matched]
    index[~matched] = len(fv) + np.arange(np.count_nonzero(~matched))
    v = np.concatenate([fv, cv[~matched]])
    cf, ff = _merge_sample_duplicates(v, index[cf], ff)
    # Only triangles with two or more patch vertices can border a crack.
    near = np.flatnonzero(np.count_nonzero(cf < len(fv), axis=1) >= 2)
    top = np.asarray(f.shape, dtype=np.float64) - 1
    patch = np.arange(len(v)) < len(fv)
    replaced, added = fill_cracks(v, np.concatenate([cf[near], ff]), len(near), top)
    keep = np.ones(len(cf), bool)
    keep[near[replaced]] = False
    cf = np.concatenate([cf[keep], added])
    near = np.count_nonzero(cf < len(fv), axis=1) >= 2
    loops = fill_loops(v, np.concatenate([cf[near], ff]), patch, top)
    if loops is None:
        return None, fraction
    return (v, np.concatenate([cf, ff, loops])), fraction



def noise_sigma(f, level) -> float:
    """Robust noise standard deviation of the air (values below the level), from a sparse sample."""
    sample = f[::3, ::3, ::3]
    air = sample[sample <= level]
    if air.size < 100:
        return 0.0
    return float(1.4826 * np.median(np.abs(air - np.median(air))))
