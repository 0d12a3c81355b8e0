"""The phantom's CT: an O-arm-like scan of the anatomy with the endoscope in it.

Paper sections 2.1 and 2.3. Each frame has its own scan (the endoscope moves
between scans). A voxel's value is

    HU = -1000 + occ_tissue * (HU_material + 1000 + texture)      (partial volume)
    HU = (1 - occ_metal) * HU + occ_metal * HU_metal               (metal)
         + streaks(metal) + noise,   clipped to [-1024, 3071]

where the occupancies come from the signed distances through the voxel's
box-Gaussian edge profile along the local surface normal (:mod:`.response`,
:meth:`.anatomy.Anatomy.occupancy`; the normal is the gradient of the distance
over each block of voxels), so the CT and the true surface share one geometry
and thick slices blur surfaces facing along the slice axis more. The
tissue-air -700 HU level then sits about a quarter voxel outside the true
surface, as partial volume places it on a real scanner
(:func:`threshold_offsets`).

Metal streaks: in every axial plane (constant k) that cuts the shaft, bright and
dark rays radiate from the metal, ``A cos(n theta + phase) exp(-r / decay)``,
with ``r`` the in-plane distance to the metal; they reach about -550 HU in air
next to the shaft (a -700 threshold picks up spurious fragments there) and fall
to a few HU at 40 mm, so the tissue surface away from the scope is intact.

Noise: Gaussian, slightly correlated (blurred white noise rescaled to its
standard deviation).

Volumes are written as NIfTI (``.nii.gz``) through SimpleITK: int16 HU, the
grid's origin, spacing and direction (LPS physical coordinates; the NIfTI
file stores them as RAS, and SimpleITK converts back on reading).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy.ndimage import distance_transform_edt, gaussian_filter
from scipy.spatial.transform import Rotation

from ..ct.io import write_image
from .materials import Material
from .response import threshold_depth, voxel_response
from .surface import Grid

HU_AIR = -1000.0
HU_MIN, HU_MAX = -1024, 3071  # the scanner's range: metal saturates at HU_MAX

# Typical HU of the phantom's tissues (soft tissue 30-60, fat about -100).
TISSUE_HU = {
    Material.CAVITY_WALL: 50.0,
    Material.LIVER: 58.0,
    Material.KIDNEY: 35.0,
    Material.KIDNEY_FASCIA: 32.0,
    Material.BOWEL: 40.0,
    Material.FAT: -100.0,
    Material.MEMBRANE: 40.0,
}


@dataclass(frozen=True)
class CTModel:
    """Scanner response of the phantom's CT.

    Attributes
    ----------
    psf_sigma_voxels : float
        Point-spread sigma beyond the voxel box, in voxels.
    noise_hu : float
        Standard deviation of the noise.
    noise_correlation_voxels : float
        Sigma of the blur that correlates the noise.
    texture_hu : float
        Amplitude of slow HU variations inside tissue.
    metal_hu : float
        Unsaturated metal value (the volume clips it to 3071).
    streak_hu : float
        Streak amplitude next to the metal.
    streak_decay_mm : float
        Decay length of the streaks.
    streak_rays : int
        Bright/dark ray pairs around the metal.
    """

    psf_sigma_voxels: float = 0.3
    noise_hu: float = 18.0
    noise_correlation_voxels: float = 0.6
    texture_hu: float = 8.0
    metal_hu: float = 9000.0
    streak_hu: float = 450.0
    streak_decay_mm: float = 9.0
    streak_rays: int = 11

    def sigma_mm(self, spacing) -> float:
        """The standard deviation (mm) of an isotropic Gaussian equivalent to the
        response of a voxel of the geometric-mean spacing (box plus point spread)."""
        h = float(np.prod(np.asarray(spacing, dtype=np.float64)) ** (1.0 / 3.0))
        return float(np.sqrt(h * h / 12.0 + (self.psf_sigma_voxels * h) ** 2))


def threshold_offsets(model: CTModel, spacing, threshold_hu: float = -700.0, tissue_hu: float = 45.0) -> dict:
    """How far outside the true surface a flat soft-tissue surface's ``threshold_hu``
    level sits (mm), for surfaces facing along each grid axis (i, j, k)."""
    fraction = (threshold_hu - HU_AIR) / (tissue_hu - HU_AIR)
    out = {}
    for name, axis in (("i", 0), ("j", 1), ("k", 2)):
        h = float(np.asarray(spacing, dtype=np.float64)[axis])
        out[name] = threshold_depth(fraction, h, model.psf_sigma_voxels * h)
    return out


class _BlockResponse:
    """The voxel response over one block, with each voxel's profile set by the
    surface normal there (the gradient of the signed distance over the block)."""

    def __init__(self, shape, grid: Grid, psf_voxels):
        self.shape, self.spacing, self.psf = tuple(int(s) for s in shape), np.asarray(grid.spacing, float), psf_voxels
        self.direction = np.asarray(grid.direction, dtype=np.float64)
        self.reach = float(np.max(self.spacing)) * (1.0 + 6.0 * psf_voxels)

    def for_normals(self, normals_ct):
        """The response for surfaces with the given unit normals (CT frame)."""
        return voxel_response(np.asarray(normals_ct) @ self.direction, self.spacing, self.psf)

    def __call__(self, d):
        field = np.asarray(d, dtype=np.float64).reshape(self.shape)
        grad = [np.gradient(field, h, axis=a) if n > 1 else np.zeros_like(field)
                for a, (n, h) in enumerate(zip(self.shape, self.spacing))]
        normal = np.stack([g.ravel() for g in grad], axis=1)
        norm = np.linalg.norm(normal, axis=1, keepdims=True)
        normal = np.where(norm > 1e-6, normal / np.maximum(norm, 1e-12), 1.0 / np.sqrt(3.0))
        return voxel_response(normal, self.spacing, self.psf)


@dataclass(frozen=True)
class CTGeometry:
    """Voxel grid of one preset (O-arm-like sizes), before placing it."""

    size: tuple
    spacing: tuple


PRESET_GEOMETRY = {
    # About 1 mm voxels, at most 200^3: fast enough for tests.
    "small": CTGeometry(size=(196, 196, 143), spacing=(1.1, 1.1, 1.05)),
    # The O-arm's 512 x 512 x 192 grid at 0.42 mm in-plane and 0.78 mm slices.
    "full": CTGeometry(size=(512, 512, 192), spacing=(0.42, 0.42, 0.78)),
}


def ct_grid(anatomy, geometry: CTGeometry, seed: int, experiment: int, oblique: bool = True) -> Grid:
    """Place a CT grid over the anatomy: centred on it, with a non-zero origin and,
    optionally, an oblique direction (an angulated O-arm, paper section 2.1).

    The grid is the same for every frame of an experiment (the scanner stays put
    while the endoscope moves), so all frames share CT coordinates.
    """
    rng = np.random.default_rng([int(seed), int(experiment), 202])
    if oblique:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        direction = Rotation.from_rotvec(np.radians(rng.uniform(5.0, 9.0)) * axis).as_matrix()
    else:
        direction = np.eye(3)
    spacing = np.asarray(geometry.spacing, dtype=np.float64)
    size = np.asarray(geometry.size)
    centre = anatomy.ct_from_anatomy[:3, 3] + rng.uniform(-3.0, 3.0, 3)
    origin = centre - direction @ (spacing * (size - 1) / 2.0)
    # Round the origin as a scanner header would (and so that it survives float32).
    origin = np.round(origin, 3)
    return Grid(origin, direction, spacing, tuple(int(s) for s in size))


@dataclass(frozen=True, eq=False)
class CTVolume:
    """A synthesised scan.

    Attributes
    ----------
    hu : (K, J, I) ndarray of int16
        HU values in SimpleITK's array order (slice k, row j, column i).
    grid : Grid
    metal_fraction : (K, J, I) ndarray of float32
        Metal occupancy (the endoscope), for diagnostics and edits.
    """

    hu: np.ndarray
    grid: Grid
    metal_fraction: np.ndarray = field(repr=False)

    def image(self) -> sitk.Image:
        return to_image(self.hu, self.grid)


def to_image(array_kji, grid: Grid) -> sitk.Image:
    """A SimpleITK image of an array in (k, j, i) order with the grid's geometry."""
    image = sitk.GetImageFromArray(np.ascontiguousarray(array_kji))
    image.SetOrigin(tuple(float(v) for v in grid.origin))
    image.SetSpacing(tuple(float(v) for v in grid.spacing))
    image.SetDirection(tuple(float(v) for v in np.asarray(grid.direction).ravel()))
    return image


def write_nifti(image: sitk.Image, path, force: bool = True) -> None:
    """Write a ``.nii.gz`` atomically (compressed, deterministic bytes); an incomplete write is refused."""
    write_image(image, path, force=force)


def _blocks(grid: Grid, block: int):
    size = np.asarray(grid.size)
    for k0 in range(0, size[2], block):
        for j0 in range(0, size[1], block):
            for i0 in range(0, size[0], block):
                start = np.array([i0, j0, k0])
                yield start, np.minimum(block, size - start)


def _texture(points, rng_values) -> np.ndarray:
    """Slow HU variation inside tissue: a sum of a few random plane waves."""
    waves, phases, amps = rng_values
    return np.sin(np.einsum("nk,wk->nw", points, waves) + phases) @ amps


def _block_layout(grid: Grid, block: int, model: CTModel):
    """The blocks of a scan, their centres and the reach beyond which a block is
    plain air for a surface at the block centre's distance."""
    half_diag = 0.5 * block * float(np.linalg.norm(grid.spacing))
    reach = 1.5 * half_diag + float(np.max(grid.spacing)) * (1.0 + 6.0 * model.psf_sigma_voxels) + 2.0
    starts = list(_blocks(grid, block))
    centres = grid.points(np.array([s + (n - 1) / 2.0 for s, n in starts]))
    return starts, centres, reach


@dataclass(frozen=True, eq=False)
class TissueOccupancy:
    """The part of a scan that the endoscope does not change: per block of voxels
    near tissue, the tissue's partial-volume occupancy and material.

    It depends on the anatomy state (fascia), the grid, the block size and the
    point spread only, so every frame of an experiment in the same state shares
    it (:func:`tissue_occupancy`); :func:`synthesize_ct` with it gives the same
    bytes as without.

    Attributes
    ----------
    fascia : bool
    block : int
    psf_sigma_voxels : float
    near : (B,) ndarray of bool
        Blocks (in :func:`synthesize_ct`'s order) near tissue.
    offsets : (B + 1,) ndarray of int64
        Where each block's voxels (i slowest, as ``Grid.block_points``) start in
        the flat arrays; a block that is not near tissue has none.
    occupancy : (N,) ndarray of float64
    material : (N,) ndarray of uint8
    """

    fascia: bool
    block: int
    psf_sigma_voxels: float
    near: np.ndarray
    offsets: np.ndarray
    occupancy: np.ndarray = field(repr=False)
    material: np.ndarray = field(repr=False)

    def of_block(self, index: int):
        """(occupancy, material) of block ``index``."""
        sl = slice(int(self.offsets[index]), int(self.offsets[index + 1]))
        return self.occupancy[sl], self.material[sl]


def tissue_layout(anatomy, fascia: bool, grid: Grid, model: CTModel, block: int = 32):
    """Which blocks of a scan are near tissue, and the flat offsets of their voxels.

    Returns
    -------
    near : (B,) ndarray of bool
    offsets : (B + 1,) ndarray of int64
    """
    starts, centres, reach = _block_layout(grid, block, model)
    near = anatomy.distance(centres, fascia=fascia)[0] < reach
    counts = np.array([int(np.prod(shape)) for _, shape in starts], dtype=np.int64) * near
    return near, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def fill_tissue_blocks(anatomy, fascia: bool, grid: Grid, model: CTModel, block: int, indices, offsets,
                       occupancy, material) -> None:
    """Compute the tissue occupancy and material of the blocks ``indices`` into the
    flat arrays (or ``.npy`` paths, opened read-write) of :class:`TissueOccupancy`."""
    if isinstance(occupancy, (str, Path)):
        occupancy = np.load(occupancy, mmap_mode="r+")
        material = np.load(material, mmap_mode="r+")
    starts = list(_blocks(grid, block))
    for index in indices:
        start, shape = starts[index]
        response = _BlockResponse(shape, grid, model.psf_sigma_voxels)
        occ, mat = anatomy.occupancy(grid.block_points(start, shape), response, fascia=fascia)
        sl = slice(int(offsets[index]), int(offsets[index + 1]))
        occupancy[sl] = occ
        material[sl] = mat
    if isinstance(occupancy, np.memmap):
        occupancy.flush()
        material.flush()


def tissue_occupancy(anatomy, fascia: bool, grid: Grid, model: CTModel, block: int = 32) -> TissueOccupancy:
    """The frame-independent part of the scans of one anatomy state (see
    :class:`TissueOccupancy`), computed here in one process."""
    near, offsets = tissue_layout(anatomy, fascia, grid, model, block)
    occupancy = np.empty(int(offsets[-1]), dtype=np.float64)
    material = np.empty(int(offsets[-1]), dtype=np.uint8)
    fill_tissue_blocks(anatomy, fascia, grid, model, block, np.flatnonzero(near), offsets, occupancy, material)
    return TissueOccupancy(bool(fascia), int(block), float(model.psf_sigma_voxels), near, offsets, occupancy,
                           material)


def synthesize_ct(anatomy, fascia: bool, pose, grid: Grid, model: CTModel, seed: int, block: int = 32,
                  tissue: TissueOccupancy | None = None) -> CTVolume:
    """Synthesise one frame's scan (paper sections 2.1, 2.3).

    Parameters
    ----------
    anatomy : Anatomy
    fascia : bool
        Whether the kidney fascia is present.
    pose : EndoscopePose or None
        The endoscope in this scan (None: anatomy only).
    grid : Grid
    model : CTModel
    seed : int
        Seed of this scan's texture, streak phases and noise.
    block : int
        Voxels per block edge (blocks far from every surface are plain air).
    tissue : TissueOccupancy, optional
        The tissue part of this anatomy state on this grid (:func:`tissue_occupancy`),
        shared by the frames; None computes it here. Same bytes either way.

    Returns
    -------
    CTVolume
    """
    if tissue is not None and (tissue.fascia != bool(fascia) or tissue.block != int(block)
                               or tissue.psf_sigma_voxels != float(model.psf_sigma_voxels)):
        raise ValueError("the tissue occupancy is of another anatomy state, block size or point spread")
    rng = np.random.default_rng([int(seed), 303])
    n_waves = 3
    waves = rng.normal(size=(n_waves, 3))
    waves *= (2 * np.pi / rng.uniform(20.0, 45.0, (n_waves, 1))) / np.linalg.norm(waves, axis=1, keepdims=True)
    texture = (waves, rng.uniform(0, 2 * np.pi, n_waves), np.full(n_waves, model.texture_hu / np.sqrt(n_waves)))
    hu_table = np.full(256, 40.0)
    for material, value in TISSUE_HU.items():
        hu_table[int(material)] = value

    size = tuple(grid.size)
    hu = np.full(size[::-1], HU_AIR, dtype=np.float32)
    metal = np.zeros(size[::-1], dtype=np.float32)
    starts, centres, reach = _block_layout(grid, block, model)
    if tissue is None:
        d_tissue = anatomy.distance(centres, fascia=fascia)[0]
        near_tissue_blocks = d_tissue < reach
    else:
        near_tissue_blocks = tissue.near
    d_metal = pose.distance(centres) if pose is not None else np.full(len(centres), np.inf)
    for index, ((start, shape), near_tissue, dm) in enumerate(zip(starts, near_tissue_blocks, d_metal)):
        near_metal = dm < reach
        if not (near_tissue or near_metal):
            continue  # air
        points = grid.block_points(start, shape)
        sl = tuple(slice(s, s + n) for s, n in zip(start[::-1], shape[::-1]))
        value = np.full(len(points), HU_AIR)
        response = _BlockResponse(shape, grid, model.psf_sigma_voxels)
        if near_tissue:
            if tissue is None:
                occ, material = anatomy.occupancy(points, response, fascia=fascia)
            else:
                occ, material = tissue.of_block(index)
            tissue_hu = hu_table[material] + _texture(points, texture)
            value = HU_AIR + occ * (tissue_hu - HU_AIR)
        if near_metal:
            d_metal = pose.distance(points)
            occ_m = response(d_metal).fraction(-d_metal)
            value = (1.0 - occ_m) * value + occ_m * model.metal_hu
            metal[sl] = occ_m.reshape(tuple(shape)).transpose(2, 1, 0)
        hu[sl] = value.reshape(tuple(shape)).transpose(2, 1, 0)

    if pose is not None:
        hu += _streaks(metal, grid, model, rng)
    noise = rng.standard_normal(hu.shape, dtype=np.float32)
    if model.noise_correlation_voxels > 0:
        noise = gaussian_filter(noise, model.noise_correlation_voxels)
        noise /= max(float(noise.std()), 1e-12)
    hu += model.noise_hu * noise
    out = np.clip(np.rint(hu), HU_MIN, HU_MAX).astype(np.int16)
    return CTVolume(out, grid, metal)


def _streaks(metal, grid: Grid, model: CTModel, rng) -> np.ndarray:
    """Radial bright/dark metal streaks in each axial plane (k = const)."""
    out = np.zeros_like(metal)
    spacing_ji = (float(grid.spacing[1]), float(grid.spacing[0]))
    ref_area = np.pi * 36.0 / (spacing_ji[0] * spacing_ji[1])  # a 12 mm shaft cut square-on
    phase0 = rng.uniform(0, 2 * np.pi)
    twist = rng.uniform(0.01, 0.03)  # radians per slice: streaks turn slowly through the volume
    jj, ii = np.mgrid[0 : metal.shape[1], 0 : metal.shape[2]].astype(np.float64)
    for k in range(metal.shape[0]):
        solid = metal[k] > 0.5
        n = int(solid.sum())
        if n == 0:
            continue
        r = distance_transform_edt(~solid, sampling=spacing_ji)
        cj, ci = np.argwhere(solid).mean(axis=0)
        theta = np.arctan2((jj - cj) * spacing_ji[0], (ii - ci) * spacing_ji[1])
        amplitude = model.streak_hu * min(1.0, np.sqrt(n / ref_area))
        pattern = np.cos(model.streak_rays * theta + phase0 + twist * k)
        out[k] = (amplitude * pattern * np.exp(-r / model.streak_decay_mm) * (~solid)).astype(np.float32)
    return out
