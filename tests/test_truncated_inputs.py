"""Truncated or damaged volume files are refused, naming the file (paper 2.3 inputs).

Ground truth: files written by SimpleITK (or a hand-packed NIfTI header) and then cut
with plain byte slicing; SimpleITK itself reads every cut NIfTI below as complete.
"""

import gzip
import os
import struct

import numpy as np
import pytest
import SimpleITK as sitk

import ct_synthetic as S
from servct_reg.ct.completeness import check_volume_file, nifti_data_extent
from servct_reg.ct.io import read_ct, read_like
from servct_reg.ct.segment import read_edits
from servct_reg.errors import InputError


def _volume(shape=(12, 20, 24), seed=0):
    # Random HU so that gzip cannot squeeze the voxels into a few bytes: cutting the
    # file in half then cuts voxel data, as it does for a real CT.
    arr = np.random.default_rng(seed).integers(-1000, 1500, shape).astype(np.int16)
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(tuple(S.SPACING))
    img.SetDirection(tuple(S.DIRECTION.ravel()))
    img.SetOrigin(tuple(S.ORIGIN))
    return arr, img


def _cut(path, keep):
    data = path.read_bytes()
    out = path.with_name("cut_" + path.name)
    out.write_bytes(data[:keep])
    return out


@pytest.mark.parametrize("suffix", [".nii.gz", ".nii"])
@pytest.mark.parametrize("how", ["half", "minus8"])
def test_cut_nifti_is_refused_naming_the_file(tmp_path, suffix, how):
    arr, img = _volume()
    path = tmp_path / f"ct{suffix}"
    sitk.WriteImage(img, str(path))
    size = path.stat().st_size
    cut = _cut(path, size // 2 if how == "half" else size - 8)
    # The defect being fixed: SimpleITK reads the cut file without complaint.
    sitk.ReadImage(str(cut))
    with pytest.raises(InputError) as err:
        read_ct(cut)
    message = str(err.value)
    assert message.startswith(str(cut) + ":") and "truncated" in message and "\n" not in message
    # The intact file still reads, voxel for voxel.
    assert np.array_equal(read_ct(path).array, arr)


def test_gzip_crc_and_length_trailer_are_checked(tmp_path):
    arr, img = _volume()
    path = tmp_path / "ct.nii.gz"
    sitk.WriteImage(img, str(path))
    data = bytearray(path.read_bytes())
    data[-8] ^= 0xFF  # first CRC-32 byte of the trailer
    bad = tmp_path / "crc.nii.gz"
    bad.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"crc\.nii\.gz: corrupt gzip stream"):
        read_ct(bad)
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01  # stored length (ISIZE) off by 2**24
    bad.write_bytes(bytes(data))
    with pytest.raises(InputError, match="corrupt gzip stream"):
        read_ct(bad)


def test_recompressed_short_nifti_is_refused_by_its_header(tmp_path):
    # An intact gzip stream around a cut .nii: only the header's size tells.
    _, img = _volume()
    raw = tmp_path / "ct.nii"
    sitk.WriteImage(img, str(raw))
    data = raw.read_bytes()
    short = tmp_path / "short.nii.gz"
    short.write_bytes(gzip.compress(data[:-100]))
    with pytest.raises(InputError, match=rf"short\.nii\.gz: truncated: {len(data) - 100} bytes .* implies {len(data)}"):
        read_ct(short)


def _nifti_header(nx, ny, nz, order, version):
    """A minimal NIfTI header (int16, unit spacing) packed by hand, in either byte order."""
    if version == 1:
        h = bytearray(352)
        struct.pack_into(order + "i", h, 0, 348)
        struct.pack_into(order + "8h", h, 40, 3, nx, ny, nz, 1, 1, 1, 1)
        struct.pack_into(order + "hh", h, 70, 4, 16)
        struct.pack_into(order + "8f", h, 76, 1, 1, 1, 1, 1, 1, 1, 1)
        struct.pack_into(order + "ff", h, 108, 352.0, 1.0)
        h[344:348] = b"n+1\0"
    else:
        h = bytearray(544)
        struct.pack_into(order + "i", h, 0, 540)
        h[4:12] = b"n+2\0\r\n\x1a\n"
        struct.pack_into(order + "hh", h, 12, 4, 16)
        struct.pack_into(order + "8q", h, 16, 3, nx, ny, nz, 1, 1, 1, 1)
        struct.pack_into(order + "q", h, 168, 544)
    return bytes(h)


@pytest.mark.parametrize("version, offset", [(1, 352), (2, 544)])
@pytest.mark.parametrize("order", ["<", ">"])
def test_nifti_header_extent_in_both_byte_orders(order, version, offset):
    assert nifti_data_extent(_nifti_header(6, 5, 4, order, version)) == (offset, 6 * 5 * 4 * 2, True)
    assert nifti_data_extent(b"\0" * 540) is None  # not a NIfTI header: left to SimpleITK


def test_big_endian_nifti_cut_by_one_voxel_is_refused(tmp_path):
    arr = (np.arange(4 * 5 * 6).reshape(4, 5, 6) - 50).astype(np.int16)
    data = _nifti_header(6, 5, 4, ">", 1) + arr.astype(">i2").tobytes()
    whole = tmp_path / "be.nii"
    whole.write_bytes(data)
    assert np.array_equal(read_ct(whole).array, arr)
    cut = tmp_path / "be_cut.nii"
    cut.write_bytes(data[:-2])
    with pytest.raises(InputError, match=r"be_cut\.nii: truncated: 590 bytes .* implies 592"):
        read_ct(cut)


def test_cut_img_of_a_header_pair_is_refused(tmp_path):
    arr, img = _volume((6, 7, 8))
    header = _write(tmp_path / "ct.hdr", img)
    assert np.array_equal(read_ct(header).array, arr)
    data = tmp_path / "ct.img"
    data.write_bytes(data.read_bytes()[:-10])
    with pytest.raises(InputError, match=rf"^{data}: truncated: 662 bytes of data where the NIfTI header implies 672"):
        read_ct(header)
    data.unlink()
    with pytest.raises(InputError, match=rf"^{header}: the header's voxels belong in a \.img file"):
        read_ct(header)


def test_cut_edits_label_map_is_refused(tmp_path):
    arr, img = _volume()
    ct = read_ct(_write(tmp_path / "ct.nii.gz", img))
    labels = np.zeros(arr.shape, np.uint8)
    labels[3:9, 4:15, 5:20] = 1
    labels[1:3, :, :] = 2
    path = tmp_path / "edits.nii.gz"
    sitk.WriteImage(ct.to_sitk(labels), str(path), useCompression=True)
    np.testing.assert_array_equal(read_edits(path, ct), labels)
    cut = _cut(path, path.stat().st_size // 2)
    with pytest.raises(InputError, match=rf"^{cut}: truncated"):
        read_edits(cut, ct)
    with pytest.raises(InputError, match="truncated"):
        read_like(cut, ct)


def _write(path, img):
    sitk.WriteImage(img, str(path))
    return path


@pytest.mark.parametrize("how", ["half", "minus8"])
def test_cut_dicom_slice_is_refused_naming_it(tmp_path, how):
    arr, _ = _volume((6, 32, 32))
    S.write_dicom_series(tmp_path, arr)
    assert np.array_equal(read_ct(tmp_path).array, arr)
    victim = tmp_path / "003.dcm"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2] if how == "half" else data[:-8])
    # The defect being fixed: GDCM's series scan leaves the cut slice out and reads five.
    reader = sitk.ImageSeriesReader()
    assert len(reader.GetGDCMSeriesFileNames(str(tmp_path))) == 5
    words = r"unreadable DICOM file of the series \(truncated or damaged\); 1 such file\(s\) in the folder: 003\.dcm$"
    with pytest.raises(InputError, match=rf"^{victim}: {words}"):
        read_ct(tmp_path)


def test_other_unreadable_dicom_files_are_named_in_a_warning(tmp_path, caplog):
    # A DICOM file of no series (here: a preamble and a header GDCM cannot use) is not a slice
    # of the CT: the series reads, and the file is named.
    arr, _ = _volume((5, 16, 16))
    S.write_dicom_series(tmp_path, arr)
    (tmp_path / "DICOMDIR").write_bytes(b"\0" * 128 + b"DICM" + b"\0" * 64)
    (tmp_path / "sr.dcm").write_bytes(b"\0" * 128 + b"DICM" + b"\2\0\0\0UL\4\0" + b"\0" * 32)
    with caplog.at_level("WARNING"):
        assert np.array_equal(read_ct(tmp_path).array, arr)
    assert [r.getMessage() for r in caplog.records if r.name == "servct_reg.ct.completeness"] == [
        f"{tmp_path}: 1 DICOM file(s) in no readable series, not read: sr.dcm"]


def test_missing_dicom_slice_is_refused(tmp_path):
    arr, _ = _volume((6, 16, 16))
    S.write_dicom_series(tmp_path, arr)
    (tmp_path / "002.dcm").unlink()
    with pytest.raises(InputError, match=r"uneven DICOM slice spacing: .* between 001\.dcm and 003\.dcm"):
        read_ct(tmp_path)


def test_other_formats_pass_the_check_untouched(tmp_path):
    _, img = _volume()
    path = _write(tmp_path / "ct.mha", img)
    check_volume_file(path)  # not NIfTI, not gzip: nothing to verify here
    cut = _cut(path, path.stat().st_size // 2)
    with pytest.raises(InputError, match="cannot read"):  # SimpleITK refuses a short MHA itself
        read_ct(cut)


def test_a_verified_file_is_not_decompressed_again_until_it_changes(tmp_path, monkeypatch):
    """A build checks each CT before any work and again when it reads it: the second check
    is skipped for the same, unchanged file, but a file changed since is checked afresh."""
    import servct_reg.ct.completeness as C

    _, img = _volume()
    path = _write(tmp_path / "ct.nii.gz", img)
    opened = []
    real_open = C.gzip.open
    monkeypatch.setattr(C.gzip, "open", lambda *a, **k: opened.append(a[0]) or real_open(*a, **k))
    monkeypatch.setattr(C, "_VERIFIED", set())
    check_volume_file(path)
    check_volume_file(tmp_path / "." / "ct.nii.gz")  # another spelling of the same file
    assert len(opened) == 1
    assert np.array_equal(read_ct(path).array, sitk.GetArrayFromImage(img))
    assert len(opened) == 1  # read_ct's own check was the remembered one
    # Same size, same mtime, damaged bytes: the ctime (and inode, when replaced) tell it changed.
    data = bytearray(path.read_bytes())
    stat = path.stat()
    data[-8:] = bytes(8)  # the CRC and length trailer
    path.write_bytes(bytes(data))
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    with pytest.raises(InputError, match="corrupt gzip stream|truncated"):
        check_volume_file(path)
    assert len(opened) == 2
    # A failed check is not remembered; cache=False always reads.
    with pytest.raises(InputError):
        check_volume_file(path)
    good = _write(tmp_path / "good.nii.gz", img)
    check_volume_file(good)
    check_volume_file(good, cache=False)
    assert len(opened) == 5


def test_the_quick_check_reads_the_header_and_trailer_and_falls_back_on_doubt(tmp_path, monkeypatch):
    """A build's check before any work (``quick``): an intact .nii.gz passes without its
    stream being decompressed; a cut one fails the trailer test and the full check then
    names the problem; a damaged CRC passes the quick check (its length is right) and is
    refused when the file is read (read_ct's full check)."""
    import servct_reg.ct.completeness as C
    from servct_reg.ct.io import volume_size

    arr, img = _volume()
    path = _write(tmp_path / "ct.nii.gz", img)
    full = []
    real = C._check_complete
    monkeypatch.setattr(C, "_check_complete", lambda *a: full.append(a[0]) or real(*a))
    monkeypatch.setattr(C, "_VERIFIED", set())
    assert volume_size(path) == arr.shape[::-1] and full == []
    size = path.stat().st_size
    for keep in (size // 2, size - 8, size - 1):
        cut = _cut(path, keep)
        with pytest.raises(InputError) as err:
            volume_size(cut)
        assert str(err.value).startswith(str(cut) + ":") and full[-1] == cut
    data = bytearray(path.read_bytes())
    data[-8] ^= 0xFF  # the CRC-32, not the length
    bad = tmp_path / "crc.nii.gz"
    bad.write_bytes(bytes(data))
    n = len(full)
    check_volume_file(bad, quick=True)
    assert len(full) == n  # the quick check cannot see it
    with pytest.raises(InputError, match="corrupt gzip stream"):
        read_ct(bad)  # the full check, when the voxels are read
