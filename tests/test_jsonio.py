"""JSON reading: OpenCV FileStorage's spelling of NaN and infinities, and the finite check."""

import math

import pytest

from servct_reg.errors import InputError
from servct_reg.jsonio import first_nonfinite, read_json


def test_opencv_spellings_are_numbers_and_strings_are_untouched(tmp_path):
    path = tmp_path / "a.json"
    path.write_text('{"a": [ .Nan, .Inf, -.Inf, 1.5 ], "s": "x .Nan \\" .Inf", "b": {"c": -.Inf}}', encoding="utf-8")
    doc = read_json(path)
    assert math.isnan(doc["a"][0]) and doc["a"][1:] == [math.inf, -math.inf, 1.5]
    assert doc["s"] == 'x .Nan " .Inf' and doc["b"]["c"] == -math.inf
    assert first_nonfinite(doc)[0] == "a[0]"
    assert first_nonfinite({"ok": [1.0, {"x": 2}], "deep": {"k": [0.0, math.inf]}}) == ("deep.k[1]", math.inf)
    assert first_nonfinite({"ok": [1.0, None, "nan"]}) is None
    with pytest.raises(InputError) as err:
        read_json(path, finite=True)
    assert str(err.value) == f"{path}: non-finite value NaN (.Nan) at a[0]; every number here must be finite"


def test_malformed_json_is_still_a_parse_error(tmp_path):
    path = tmp_path / "b.json"
    path.write_text('{"a": .Nanx}', encoding="utf-8")
    with pytest.raises(InputError, match=r"b\.json: not valid JSON"):
        read_json(path)
