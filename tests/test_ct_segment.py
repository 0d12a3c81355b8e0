"""Segmentation of tissue and endoscope (paper 2.3). Ground truth: analytic synthetic volumes."""

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

import ct_synthetic as S
from servct_reg.ct.segment import SegmentationOptions, read_edits, segment
from servct_reg.errors import InputError

SHAPE = (60, 70, 80)
SIGMA = 0.5


@pytest.fixture(scope="module")
def scene():
    """A tissue ball with an enclosed gas pocket, a speck of tissue in the air, and a scope."""
    c = S.centre_of(SHAPE)
    u = S.DIRECTION @ np.array([1.0, 0, 0])  # along the volume's i axis
    ball = c - 6 * u
    pocket = ball + np.array([1.0, 2.0, 0.0])
    speck = c + 14 * u + S.DIRECTION @ np.array([0, 12.0, 0])
    axis = S.DIRECTION @ np.array([0.3, 0.1, 1.0])
    scope = S.Scope(back=c + 12 * u - 50 * axis / np.linalg.norm(axis), axis=axis, length=50.0, radius=2.5)
    objects = [
        (lambda p: np.maximum(S.sphere_sdf(p, ball, 11.0), -S.sphere_sdf(p, pocket, 3.0)), S.TISSUE),
        (lambda p: S.sphere_sdf(p, speck, 1.5), S.TISSUE),
        (scope.sdf, S.METAL),
    ]
    arr = S.volume(SHAPE, objects, sigma=SIGMA, noise_hu=10, seed=3)
    ct = S.ct_volume(arr)
    return dict(ct=ct, ball=ball, pocket=pocket, speck=speck, scope=scope)


def test_tissue_endoscope_cavity_and_speck(scene):
    ct = scene["ct"]
    seg = segment(ct)
    p = S.voxel_centres(SHAPE)
    # The gas pocket is enclosed by tissue: filled. The speck is another component: dropped.
    in_pocket = S.sphere_sdf(p, scene["pocket"], 3.0) < -0.5
    assert in_pocket.sum() > 100 and seg.tissue[in_pocket].all()
    assert seg.cavities_filled == 1 and seg.cavity_voxels_filled >= in_pocket.sum()
    in_speck = S.sphere_sdf(p, scene["speck"], 1.5) < -0.3
    assert in_speck.any() and not seg.tissue[in_speck].any()
    assert seg.tissue_kept_components == 1 and seg.tissue_discarded >= in_speck.sum()
    # Tissue = the ball at the -700 HU iso-surface (to within the noise near the boundary).
    d_iso = S.iso_offset(-700, S.TISSUE, SIGMA)
    ball_sdf = S.sphere_sdf(p, scene["ball"], 11.0)
    assert seg.tissue[ball_sdf < d_iso - 0.2].all()
    assert not seg.tissue[ball_sdf > d_iso + 0.2].any()
    # Endoscope = voxels at or above 2885 HU: inside the analytic cylinder by the blur's offset.
    d_metal = S.iso_offset(2885, S.METAL, SIGMA)
    scope_sdf = scene["scope"].sdf(p)
    assert seg.endoscope[scope_sdf < d_metal - 0.1].all()
    assert not seg.endoscope[scope_sdf > d_metal + 0.1].any()
    assert seg.endoscope_components == 1 and seg.endoscope_voxels == int(seg.endoscope.sum())
    # Nothing of the tissue within the margin of the endoscope mask.
    dist = ndimage.distance_transform_edt(~seg.endoscope, sampling=ct.spacing[::-1])
    assert not seg.tissue[dist <= seg.options.endoscope_margin_mm].any()
    assert seg.tissue_voxels == int(seg.tissue.sum())
    assert seg.tissue_hu == pytest.approx(S.TISSUE, abs=15) and seg.air_hu == pytest.approx(S.AIR, abs=15)


def test_hand_edits_add_and_remove_exactly(scene, tmp_path):
    ct = scene["ct"]
    plain = segment(ct)
    edits = np.zeros(ct.shape, np.uint8)
    edits[5:8, 10:20, 10:20] = 1  # a membrane in the air
    edits[28:32, 30:36, 20:30] = 2  # a bite out of the ball
    path = tmp_path / "edits.nii.gz"
    sitk.WriteImage(ct.to_sitk(edits), str(path))
    labels = read_edits(path, ct)
    seg = segment(ct, edits=labels)
    add, remove = labels == 1, labels == 2
    assert seg.tissue[add].all() and not seg.tissue[remove].any()
    expected = (plain.tissue | add) & ~remove
    assert np.array_equal(seg.tissue, expected)
    assert seg.edit_added == int((add & ~plain.tissue).sum()) > 0
    assert seg.edit_removed == int((remove & plain.tissue).sum()) > 0


def test_edits_in_another_geometry_or_with_unknown_labels_are_refused(scene, tmp_path):
    ct = scene["ct"]
    image = ct.to_sitk(np.zeros(ct.shape, np.uint8))
    image.SetSpacing(tuple(ct.spacing * 1.01))
    sitk.WriteImage(image, str(tmp_path / "spacing.nii.gz"))
    with pytest.raises(InputError, match="spacing"):
        read_edits(tmp_path / "spacing.nii.gz", ct)
    labels = np.zeros(ct.shape, np.uint8)
    labels[0, 0, 0] = 3
    sitk.WriteImage(ct.to_sitk(labels), str(tmp_path / "three.nii.gz"))
    with pytest.raises(InputError, match=r"found \[3\]"):
        read_edits(tmp_path / "three.nii.gz", ct)
    floats = np.zeros(ct.shape, np.float32)
    floats[1, 1, 1] = 2.0
    sitk.WriteImage(ct.to_sitk(floats), str(tmp_path / "float.nii.gz"))
    assert read_edits(tmp_path / "float.nii.gz", ct)[1, 1, 1] == 2
    with pytest.raises(InputError, match="shape"):
        segment(ct, edits=np.zeros((2, 2, 2), np.uint8))


def test_no_endoscope_voxel_is_a_clear_error():
    arr = S.volume(SHAPE, [(lambda p: S.sphere_sdf(p, S.centre_of(SHAPE), 10.0), S.TISSUE)], sigma=SIGMA)
    ct = S.ct_volume(arr, source="noscope.nii.gz")
    with pytest.raises(InputError) as err:
        segment(ct)
    assert str(err.value).startswith("noscope.nii.gz: no voxel at or above the endoscope threshold 2885")
    seg = segment(ct, SegmentationOptions(require_endoscope=False))
    assert seg.endoscope_voxels == 0 and seg.tissue_voxels > 0


def test_seed_keeps_the_component_it_is_in(scene):
    ct = scene["ct"]
    seg = segment(ct, SegmentationOptions(tissue_seeds_mm=(tuple(scene["speck"]),)))
    p = S.voxel_centres(SHAPE)
    assert seg.tissue[S.sphere_sdf(p, scene["speck"], 1.5) < -0.3].all()
    assert not seg.tissue[S.sphere_sdf(p, scene["ball"], 11.0) < -1].any()
    with pytest.raises(InputError, match="seed"):
        segment(ct, SegmentationOptions(tissue_seeds_mm=((1e4, 0.0, 0.0),)))


def test_cavity_holding_the_endoscope_is_kept_open():
    # A closed tissue shell with the scope inside it: the air inside is where the camera
    # is, so it must not be filled although no air path leads to the border.
    c = S.centre_of(SHAPE)
    axis = S.DIRECTION @ np.array([0.0, 0.0, 1.0])
    scope = S.Scope(back=c - 8 * axis, axis=axis, length=12.0, radius=2.0)
    shell = lambda p: np.maximum(S.sphere_sdf(p, c, 15.0), -S.sphere_sdf(p, c, 11.0))  # noqa: E731
    arr = S.volume(SHAPE, [(shell, S.TISSUE), (scope.sdf, S.METAL)], sigma=SIGMA)
    seg = segment(S.ct_volume(arr))
    p = S.voxel_centres(SHAPE)
    inner_air = (S.sphere_sdf(p, c, 11.0) < -1) & (scope.sdf(p) > 3)
    assert inner_air.sum() > 1000 and not seg.tissue[inner_air].any()
    assert seg.cavities_filled == 0
    # Without the scope the same shell's inside is an enclosed cavity, and filled.
    empty = segment(S.ct_volume(S.volume(SHAPE, [(shell, S.TISSUE)], sigma=SIGMA)),
                    SegmentationOptions(require_endoscope=False))  # fmt: skip
    assert empty.cavities_filled == 1 and empty.tissue[inner_air].all()
