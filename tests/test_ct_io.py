"""CT input and geometry (paper 2.3). Ground truth: analytic, and SimpleITK's own index-to-physical map."""

import os

import numpy as np
import pytest
import SimpleITK as sitk

import ct_synthetic as S
from servct_reg.ct.io import CTVolume, check_same_geometry, from_sitk, read_ct, read_like, write_volume
from servct_reg.errors import InputError


def oblique_image(shape_zyx=(6, 7, 8), dtype=np.int16):
    arr = (np.arange(np.prod(shape_zyx)).reshape(shape_zyx) % 1500 - 1000).astype(dtype)
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(tuple(S.SPACING))
    img.SetDirection(tuple(S.DIRECTION.ravel()))
    img.SetOrigin(tuple(S.ORIGIN))
    return arr, img


def test_landmark_voxel_maps_to_its_mm_position():
    # Analytic: p = origin + D @ (spacing * ijk); also SimpleITK's own transform of the same index.
    arr, img = oblique_image()
    ct = from_sitk(img, "oblique")
    ijk = np.array([7, 2, 5])
    expected = S.ORIGIN + S.DIRECTION @ (S.SPACING * ijk)
    np.testing.assert_allclose(img.TransformIndexToPhysicalPoint(tuple(int(v) for v in ijk)), expected, atol=1e-9)
    np.testing.assert_allclose(ct.index_to_physical(ijk), expected, atol=1e-9)
    # The array is (z, y, x): the same voxel is arr[5, 2, 7].
    np.testing.assert_allclose(ct.zyx_to_physical([5, 2, 7]), expected, atol=1e-9)
    assert ct.array[5, 2, 7] == sitk.GetArrayViewFromImage(img)[5, 2, 7] == img[7, 2, 5]
    cont = np.array([1.25, 3.5, 0.75])
    np.testing.assert_allclose(
        ct.index_to_physical(cont), img.TransformContinuousIndexToPhysicalPoint(tuple(cont)), atol=1e-9
    )


def test_conversions_are_vectorised_inverses():
    ct = S.ct_volume(np.zeros((6, 7, 8), np.int16))
    rng = np.random.default_rng(1)
    ijk = rng.uniform(-1, 9, (2, 5, 3))
    p = ct.index_to_physical(ijk)
    assert p.shape == (2, 5, 3)
    np.testing.assert_allclose(ct.physical_to_index(p), ijk, atol=1e-9)
    np.testing.assert_allclose(ct.physical_to_zyx(p), ijk[..., ::-1], atol=1e-9)
    np.testing.assert_allclose(ct.ct_from_index[:3, :3] @ ijk[0, 0] + ct.ct_from_index[:3, 3], p[0, 0], atol=1e-9)
    np.testing.assert_allclose(ct.ct_from_zyx[:3, :3] @ ijk[0, 0, ::-1] + ct.ct_from_zyx[:3, 3], p[0, 0], atol=1e-9)
    # Voxel cells span index -0.5 .. n - 0.5.
    inside = ct.contains(ct.index_to_physical([[-0.49, 0, 0], [7.49, 6, 5], [-0.51, 0, 0], [3, 6.6, 2]]))
    assert inside.tolist() == [True, True, False, False]


@pytest.mark.parametrize("suffix", [".nii.gz", ".nrrd", ".mha"])
def test_read_formats_keep_values_and_geometry(tmp_path, suffix):
    arr, img = oblique_image()
    path = tmp_path / f"ct{suffix}"
    sitk.WriteImage(img, str(path))
    ct = read_ct(path)
    assert ct.shape == arr.shape and np.array_equal(ct.array, arr)
    tol = 1e-5 if suffix == ".nii.gz" else 1e-9  # NIfTI stores float32
    np.testing.assert_allclose(ct.spacing, S.SPACING, rtol=tol)
    np.testing.assert_allclose(ct.direction, S.DIRECTION, atol=tol)
    np.testing.assert_allclose(ct.origin, S.ORIGIN, atol=1e-3 if suffix == ".nii.gz" else 1e-9)


def test_read_dicom_series_folder(tmp_path):
    arr, img = oblique_image((5, 6, 7))
    S.write_dicom_series(tmp_path, arr)
    ct = read_ct(tmp_path)
    assert np.array_equal(ct.array, arr)
    np.testing.assert_allclose(ct.spacing, S.SPACING, rtol=1e-6)
    np.testing.assert_allclose(ct.direction, S.DIRECTION, atol=1e-6)
    np.testing.assert_allclose(ct.origin, S.ORIGIN, atol=1e-6)


def _mha(path, spacing="1 1 1", matrix="1 0 0 0 1 0 0 0 1"):
    header = (
        "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n"
        f"TransformMatrix = {matrix}\nOffset = 0 0 0\nElementSpacing = {spacing}\nDimSize = 5 4 3\n"
        "ElementType = MET_SHORT\nElementDataFile = LOCAL\n"
    )
    path.write_bytes(header.encode() + np.full((3, 4, 5), -1000, np.int16).tobytes())
    return path


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(spacing="0 1 1"), "spacing"),
        (dict(spacing="nan 1 1"), "spacing"),
        (dict(matrix="1 0 0 1 0 0 0 0 1"), "direction"),  # singular
        (dict(matrix="1 0 0 0.5 1 0 0 0 1"), "orthonormal"),  # sheared
    ],
)
def test_degenerate_geometry_files_are_refused(tmp_path, kwargs, words):
    path = _mha(tmp_path / "bad.mha", **kwargs)
    with pytest.raises(InputError) as err:
        read_ct(path)
    assert str(path) in str(err.value) and words in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    "spacing, direction, words",
    [
        ([0.5, 0.0, 1.0], np.eye(3), "spacing"),
        ([0.5, np.nan, 1.0], np.eye(3), "spacing"),
        ([0.5, 0.7, -1.0], np.eye(3), "spacing"),
        ([1, 1, 1], [[1, 0, 0], [1, 0, 0], [0, 0, 1]], "singular"),
        ([1, 1, 1], [[1, 0.02, 0], [0, 1, 0], [0, 0, 1]], "orthonormal"),
    ],
)
def test_degenerate_geometry_objects_are_refused(spacing, direction, words):
    with pytest.raises(InputError, match=words):
        CTVolume(np.zeros((2, 3, 4), np.int16), [0, 0, 0], spacing, direction, "vol")


def test_nan_voxels_missing_files_and_2d_images_are_refused(tmp_path):
    arr, img = oblique_image(dtype=np.float32)
    arr[1, 2, 3] = np.nan
    bad = sitk.GetImageFromArray(arr)
    sitk.WriteImage(bad, str(tmp_path / "nan.mha"))
    with pytest.raises(InputError, match="NaN"):
        read_ct(tmp_path / "nan.mha")
    with pytest.raises(InputError, match="no such file"):
        read_ct(tmp_path / "missing.nii.gz")
    sitk.WriteImage(sitk.Image(4, 5, sitk.sitkInt16), str(tmp_path / "flat.mha"))
    with pytest.raises(InputError, match="3D"):
        read_ct(tmp_path / "flat.mha")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="DICOM"):
        read_ct(tmp_path / "empty")


def test_written_mask_has_the_ct_geometry_and_mismatch_is_named(tmp_path):
    ct = S.ct_volume(np.zeros((6, 7, 8), np.int16))
    mask = np.zeros(ct.shape, bool)
    mask[2:4, 1:5, 3] = True
    out = write_volume(mask, ct, tmp_path / "mask.nii.gz")
    back = sitk.ReadImage(str(out))
    assert sitk.GetArrayFromImage(back).dtype == np.uint8
    assert np.array_equal(sitk.GetArrayFromImage(back).astype(bool), mask)
    check_same_geometry(back, ct, out)  # float32 storage passes the tolerances
    np.testing.assert_array_equal(read_like(out, ct), mask)
    with pytest.raises(InputError, match="exists"):
        write_volume(mask, ct, out)
    shifted = ct.to_sitk(mask)
    shifted.SetOrigin(tuple(ct.origin + [0.3, 0, 0]))
    sitk.WriteImage(shifted, str(tmp_path / "shifted.nii.gz"))
    with pytest.raises(InputError, match="origin differs"):
        read_like(tmp_path / "shifted.nii.gz", ct)
    small = sitk.Image(8, 7, 5, sitk.sitkUInt8)
    with pytest.raises(InputError, match="size 8x7x5"):
        check_same_geometry(small, ct, "small.nii.gz")
    assert not [n for n in os.listdir(tmp_path) if n.startswith(".")]  # no temporary left behind
