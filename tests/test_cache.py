"""The stage cache (servct_reg.cache, docs/scale.md) against real builds of the small phantom
(both cases of the test run's ``small_build``): a cold build with the cache gives the bytes of
the build without it, a rerun reads every stage back, a marks edit recomputes only its frame
from the alignment on, corrupt and foreign entries are recomputed, and another source digest
finds nothing. The ground truth throughout is the uncached build's own bytes."""

import json
import logging
import multiprocessing
import pickle
import shutil
from dataclasses import fields

import numpy as np
import pytest

from servct_reg import cache as cache_module
from servct_reg.cache import MAGIC, StageCache, decode_value, default_cache_dir, encode_value, source_digest
from servct_reg.case import read_case
from servct_reg.pipeline import BuildOptions, build_dataset, case_options, frame_geometry, load_calibration
from servct_reg.pipeline.frame import KEYED_OPTIONS, UNKEYED_OPTIONS, frame_keys

CT_STAGES = ("segmentation", "endoscope_ends", "endoscope", "surface")
FROM_ALIGNMENT = ("alignment", "consensus", "reference", "pose_sigma", "uncertainty", "overlays")


def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "timings.json"}


def _differing(a, b):
    fa, fb = _files(a), _files(b)
    assert fa.keys() == fb.keys()
    return [k for k in fa if fa[k] != fb[k]]


def _records(result):
    return {r.id: r.cache_record for c in result.cases for r in c.frames}


def _entries_by_stage(root):
    found = {}
    for path in sorted((root / f"v{cache_module.FORMAT_VERSION}").rglob("*.entry")):
        found.setdefault(path.parent.name, []).append(path)
    return found


class Built:
    def __init__(self, cache, result, out, snapshot=None):
        self.cache, self.result, self.out, self.snapshot = cache, result, out, snapshot


@pytest.fixture(scope="module")
def cold(small_build, tmp_path_factory):
    """A build of the small_build's cases with an empty cache (its stages all computed and stored)."""
    root = tmp_path_factory.mktemp("cache")
    cache = StageCache(root / "stage-cache")
    out = root / "cold"
    return Built(cache, build_dataset(small_build.case_paths, out, small_build.options, cache=cache), out)


@pytest.fixture(scope="module")
def warm(cold, small_build):
    """The same build again on the filled cache, and a copy of the cache as the two builds left it."""
    cache = cold.cache.fork()
    out = cold.out.parent / "warm"
    result = build_dataset(small_build.case_paths, out, small_build.options, cache=cache)
    snapshot = cold.out.parent / "snapshot"
    shutil.copytree(cache.root, snapshot)
    return Built(cache, result, out, snapshot)


def test_a_cold_build_with_the_cache_writes_the_uncached_bytes(cold, small_build):
    assert _differing(small_build.out, cold.out) == []  # build_report.json and manifest.json included
    for record in _records(cold.result).values():
        assert record and all(c["hits"] == 0 and c["misses"] == 1 for c in record.values()), record
    assert set(_records(cold.result)[2]) >= {*CT_STAGES, "estimates", "scan_registration", "texture_decision",
                                              *FROM_ALIGNMENT, "reference_rgb"}
    assert cold.cache.record()["calibration"] == {"hits": 0, "misses": 2}


def test_a_rerun_reads_every_stage_back_and_writes_the_same_bytes(cold, warm, small_build):
    assert _differing(small_build.out, warm.out) == []
    records = _records(warm.result)
    assert records.keys() == _records(cold.result).keys()
    for frame_id, record in records.items():
        assert record.keys() == _records(cold.result)[frame_id].keys()
        assert all(c == {"hits": 1, "misses": 0} for c in record.values()), (frame_id, record)
    assert warm.cache.record()["calibration"] == {"hits": 2, "misses": 0}
    # The frames' results themselves, not only the files: the averaged pose and the alignments.
    for a, b in zip(cold.result.cases, warm.result.cases):
        for fa, fb in zip(a.frames, b.frames):
            assert np.array_equal(fa.consensus.cam_from_ct, fb.consensus.cam_from_ct)
            assert [x.cost for x in fa.alignments] == [x.cost for x in fb.alignments]
            assert np.array_equal(fa.uncertainty.disparity_std, fb.uncertainty.disparity_std, equal_nan=True)


def test_a_case_folder_moved_elsewhere_reads_every_stage_back(warm, small_build, tmp_path):
    """Keys hold the inputs' bytes, not their paths: the Experiment 2 case (CT, edits, marks,
    images, chessboards and its textured scan) copied to another folder hits every stage."""
    moved = tmp_path / "moved"
    shutil.copytree(small_build.case_paths[1].parent, moved)
    cache = warm.cache.fork()
    built = build_dataset([moved / small_build.case_paths[1].name], tmp_path / "out", small_build.options,
                          cache=cache)
    record = _records(built)[2]
    assert "scan_registration" in record and "texture_decision" in record
    assert all(c == {"hits": 1, "misses": 0} for c in record.values()), record
    assert cache.record()["scan"] == {"hits": 1, "misses": 0}


def _move_left_camera_mark(marks_path, dx_mm):
    doc = json.loads(marks_path.read_text())
    points = doc["markups"][0]["controlPoints"]
    point = next(p for p in points if p["label"] == "left_camera")
    point["position"][0] += dx_mm  # the file's own format (3D Slicer markups, LPS mm here)
    marks_path.write_text(json.dumps(doc, indent=4))


def test_editing_one_frames_marks_recomputes_that_frame_from_its_alignment_only(
        warm, small_build, phantom_expt1, tmp_path):
    case_dir = tmp_path / "expt1"
    shutil.copytree(phantom_expt1.result.case_path.parent, case_dir)  # never the shared fixture's files
    case = read_case(case_dir / phantom_expt1.result.case_path.name)
    assert case.frames[0].marks is not None and case.frames[0].marks.suffix == ".json"
    _move_left_camera_mark(case.frames[0].marks, 0.5)
    cache = warm.cache.fork()
    out = tmp_path / "edited"
    built = build_dataset([case.path, small_build.case_paths[1]], out, small_build.options, cache=cache)
    records = _records(built)
    edited, other = records[1], records[2]
    for stage in (*CT_STAGES, "estimates"):  # the CT and the images did not change
        assert edited[stage] == {"hits": 1, "misses": 0}, stage
    for stage in FROM_ALIGNMENT:
        assert edited[stage] == {"hits": 0, "misses": 1}, stage
    assert all(c == {"hits": 1, "misses": 0} for c in other.values()), other
    assert cache.record()["calibration"] == {"hits": 2, "misses": 0}  # the copied chessboards' bytes
    # The other frame's files are the uncached build's; the edited frame's initial pose moved.
    differing = _differing(small_build.out, out)
    assert differing and all("Experiment_1" in k or k in ("build_report.json", "manifest.json") for k in differing)
    before = small_build.result.frame(1).initial_pose.cam_from_ct
    assert not np.allclose(built.frame(1).initial_pose.cam_from_ct, before, atol=1e-9, rtol=0)


def test_corrupt_and_foreign_entries_are_recomputed_with_the_same_bytes(warm, small_build, tmp_path, caplog):
    root = tmp_path / "stage-cache"
    shutil.copytree(warm.snapshot, root)  # the two frames' entries only
    cache = StageCache(root)
    entries = _entries_by_stage(root)
    assert len(entries["segmentation"]) == len(entries["reference"]) == len(entries["overlays"]) == 2
    truncated = entries["segmentation"][0]
    truncated.write_bytes(truncated.read_bytes()[:-100])  # a write cut short
    flipped = entries["reference"][0]
    data = bytearray(flipped.read_bytes())
    data[len(data) // 2] ^= 0x40  # one bit of the payload
    flipped.write_bytes(bytes(data))
    foreign, victim = entries["overlays"]
    shutil.copyfile(foreign, victim)  # a valid entry under another key's name
    # No magic: the endoscope is then located again with the stored end as its hint, not the marks,
    # and must come out as the marks made it (the uncached build's bytes below).
    no_magic = entries["endoscope"][0]
    no_magic.write_bytes(b"\0" + no_magic.read_bytes()[1:])
    out = tmp_path / "again"
    with caplog.at_level(logging.WARNING, logger="servct_reg.cache"):
        built = build_dataset(small_build.case_paths, out, small_build.options, cache=cache)
    assert _differing(small_build.out, out) == []
    records = _records(built).values()
    bad = ("segmentation", "endoscope", "reference", "overlays")
    assert {s: sum(r.get(s, {}).get("rejected", 0) for r in records) for s in bad} == dict.fromkeys(bad, 1)
    assert sum(c.get("rejected", 0) for r in records for c in r.values()) == 4
    messages = " ".join(r.getMessage() for r in caplog.records)
    for reason in ("truncated", "checksum", "another key", "no magic"):
        assert reason in messages, reason
    # Only the four bad entries were recomputed: the keys after them hold upstream keys, not values.
    assert sum(c["misses"] for r in records for c in r.values()) == 4
    for path in (truncated, flipped, victim, no_magic):  # each written anew, whole
        assert cache.load(path.parent.name, path.stem) is not cache_module._MISSING


def test_another_source_digest_finds_none_of_the_entries(warm, small_build, phantom_expt1):
    """What editing any source file does: every key changes. The calibration and the CT steps are
    looked up for real (and computed again); the later stages' keys are looked for in the folder."""
    case, inputs = phantom_expt1.case, phantom_expt1.case.frames[0]
    options = case_options(case, small_build.options)
    later = ("estimates", *FROM_ALIGNMENT)
    for source, expected in ((source_digest(), True), ("0" * 64, False)):
        cache = StageCache(warm.cache.root, source=source)
        calibration = load_calibration(case, cache=cache)
        geometry = frame_geometry(inputs, calibration, options, cache=cache)
        counts = {"hits": 1, "misses": 0} if expected else {"hits": 0, "misses": 1}
        assert all(cache.record()[s] == counts for s in ("calibration", *CT_STAGES)), cache.record()
        keys = frame_keys(cache, inputs, calibration, options, geometry)
        assert [cache.path(s, keys[s]).exists() for s in later] == [expected] * len(later)


# -- the store itself (no build) ---------------------------------------------------------------


def test_every_build_option_is_in_a_key_or_said_to_change_no_stage():
    assert {f.name for f in fields(BuildOptions)} == set(KEYED_OPTIONS) | set(UNKEYED_OPTIONS)
    assert not set(KEYED_OPTIONS) & set(UNKEYED_OPTIONS)


def test_an_entry_naming_a_class_outside_the_package_is_refused_and_recomputed(tmp_path, caplog):
    cache = StageCache(tmp_path)
    key = cache.key("demo", x=1)
    assert cache.get_or_compute("demo", key, lambda: {"a": np.arange(3)})["a"].tolist() == [0, 1, 2]
    # Well-formed entries (magic, key, checksum right) whose value names a function outside the
    # package, or a function of it (not a class): loading either would run what the file says.
    import hashlib

    for name in ("os:system", "servct_reg.cli:main"):
        payload = _npz_with_tree(json.dumps([{"$o": name, "id": 0, "s": "echo pwned"}, []]).encode())
        header = {"format": cache_module.FORMAT_VERSION, "stage": "demo", "key": key,
                  "payload_bytes": len(payload), "payload_sha256": hashlib.sha256(payload).hexdigest()}
        cache.path("demo", key).write_bytes(MAGIC + json.dumps(header).encode() + b"\n" + payload)
        with caplog.at_level(logging.WARNING, logger="servct_reg.cache"):
            assert cache.get_or_compute("demo", key, lambda: "recomputed") == "recomputed"
        assert "not a class of this package" in caplog.text
        caplog.clear()
        assert cache.get_or_compute("demo", key, lambda: "again") == "recomputed"  # stored anew, valid
    assert cache.record()["demo"] == {"hits": 2, "misses": 3, "rejected": 2}


def _npz_with_tree(tree: bytes) -> bytes:
    import io
    import zipfile

    buf, raw = io.BytesIO(), io.BytesIO()
    np.lib.format.write_array(raw, np.frombuffer(tree, dtype=np.uint8), allow_pickle=False)
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("__tree__.npy", raw.getvalue())
    return buf.getvalue()


def test_values_come_back_with_their_types_and_shared_arrays():
    from servct_reg.reference import Occlusion

    mask = np.random.default_rng(0).random((5, 6, 7)) > 0.5
    value = {"mask": mask, "again": mask, 3: (1, 2.5, float("nan"), np.float32(3), np.int64(4), True, None),
             "occlusion": Occlusion.VALID, "fortran": np.asfortranarray(np.arange(12.0).reshape(3, 4)),
             "empty": np.zeros((0, 3))}
    back = decode_value(encode_value(value))
    assert list(back) == list(value) and back["again"] is back["mask"] and np.array_equal(back["mask"], mask)
    assert [type(x) for x in back[3]] == [type(x) for x in value[3]] and np.isnan(back[3][2])
    assert type(back["occlusion"]) is Occlusion and np.array_equal(back["fortran"], value["fortran"])
    with pytest.raises(cache_module.CacheFormatError):
        encode_value({"f": lambda: 0})


def _store_many(root, key, n, read):
    cache = StageCache(root, source="s")
    value = {"x": np.arange(200_000, dtype=np.float64)}
    for _ in range(n):
        assert cache.store("race", key, value)
    read.wait(60)  # until the reader has read an entry: the second half is stored while it reads
    for _ in range(n):
        assert cache.store("race", key, value)


def test_two_processes_storing_one_key_at_once_leave_a_valid_entry(tmp_path):
    cache = StageCache(tmp_path, source="s")
    key = cache.key("race", x=1)
    ctx = multiprocessing.get_context("spawn")
    read = ctx.Event()
    writers = [ctx.Process(target=_store_many, args=(tmp_path, key, 10, read)) for _ in range(2)]
    for w in writers:
        w.start()
    seen = 0
    while any(w.is_alive() for w in writers):
        found = cache.load("race", key)
        if found is not cache_module._MISSING:
            seen += 1
            assert found[0]["x"][-1] == 199_999
            read.set()
    for w in writers:
        w.join()
        assert w.exitcode == 0
    assert seen > 0  # entries were read (whole) while the two processes wrote
    assert cache.rejected == {} and cache.load("race", key)[0]["x"].size == 200_000
    assert not list(cache.path("race", key).parent.glob(".*.tmp"))  # no temporaries left


def test_the_cache_pickles_and_finds_its_folder(tmp_path, monkeypatch):
    cache = StageCache(tmp_path / "c")
    cache.merge({"surface": {"hits": 2, "misses": 1}})
    back = pickle.loads(pickle.dumps(cache))
    assert back.root == cache.root and back.record() == {"surface": {"hits": 2, "misses": 1}}
    monkeypatch.setenv("SERVCT_REG_CACHE", str(tmp_path / "env"))
    assert default_cache_dir() == tmp_path / "env"
    monkeypatch.delenv("SERVCT_REG_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "servct-reg"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative")  # ignored, as the XDG rule says
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "servct-reg"

