"""`load_json`: every way a JSON file can fail is one `InputFileError` line that
starts with the path, in milliseconds; everything JSON allows comes back as
`json.loads` gives it (issue 13: big integer literals, deep nesting, bad UTF-8)."""

import json
import math
import os
import time

import pytest

from phongfit._files import InputFileError
from phongfit._jsonio import MAX_DEPTH, MAX_INT_DIGITS, load_json


def _file(tmp_path, data: bytes, name="f.json"):
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(
    "data, expected",
    [
        (b'{"a": [1, -2.5, "x[{\\"]}"], "b": {"c": null, "d": true}}', {"a": [1, -2.5, 'x[{"]}'], "b": {"c": None, "d": True}}),
        (b"\xef\xbb\xbf" + b'{"a": 1}', {"a": 1}),  # a UTF-8 byte-order mark is skipped
        (b'{"a": "\\ud83d\\ude00 \xc3\xa9"}', {"a": "\U0001f600 \u00e9"}),  # a surrogate pair is one character
        (b"[" * MAX_DEPTH + b"]" * MAX_DEPTH, json.loads("[" * MAX_DEPTH + "]" * MAX_DEPTH)),
        (b'{"a": ' + b"7" * MAX_INT_DIGITS + b"}", {"a": int("7" * MAX_INT_DIGITS)}),
        (b'"just a string"', "just a string"),
    ],
    ids=["plain", "bom", "unicode", "max-depth", "max-digits", "not-an-object"],
)
def test_valid_json_reads_as_json_loads(tmp_path, data, expected):
    assert load_json(_file(tmp_path, data), "scene") == expected


def test_nan_infinity_and_overflowing_floats_are_kept_for_the_validator(tmp_path):
    """The scene validator names the field ("material.rho_d: must be finite"):
    `load_json` keeps these values for it."""
    path = _file(tmp_path, b'{"a": NaN, "b": -Infinity, "c": 1e999, "d": ' + b"9" * 400 + b".5}")
    v = load_json(path, "scene")
    assert math.isnan(v["a"]) and v["b"] == -math.inf and v["c"] == math.inf and v["d"] == math.inf


@pytest.mark.parametrize(
    "data, words",
    [
        (b'{"mesh": {', "not valid JSON (line 1, column 11: Expecting property name enclosed in double quotes)"),
        (b'{"a": 1}\n{"b": 2}', "not valid JSON (line 2, column 1: Extra data)"),
        (b"", "not valid JSON (line 1, column 1: Expecting value)"),
        (b'{"a": "\xff\xfe"}', "not valid JSON (the scene file is not UTF-8 text: byte 8, line 1)"),
        (b'\xff\xfe{\x00"\x00a\x00"\x00:\x001\x00}\x00', "not UTF-8 text: byte 1"),  # UTF-16: json.loads(bytes) would take it
        (b'{"a": "\x01"}', "Invalid control character"),
        (b'{"fov_y": ' + b"1" * (MAX_INT_DIGITS + 1) + b"}", f"an integer literal of {MAX_INT_DIGITS + 1} digits (at most {MAX_INT_DIGITS})"),
        (b'{"fov_y": -' + b"1" * 10_000 + b"}", "an integer literal of 10000 digits"),
        (b"[" * (MAX_DEPTH + 1) + b"]" * (MAX_DEPTH + 1), f"arrays and objects nested more than {MAX_DEPTH} deep"),
        (b"[" * 1000 + b"]" * 1000, "nested more than"),  # json.loads: RecursionError
        (b'{"a":' * 100_000, "nested more than"),
        (b'{"a": 1, "b": {"c": 2, "c": 3}}', 'the key "c" appears twice in one object'),
        (b'{"mesh": {"path": "\\ud800.obj"}}', "a string holds the lone UTF-16 surrogate \\ud800"),
    ],
    ids=["truncated", "extra", "empty", "bad-utf8", "utf16", "control", "digits", "digits-negative",
         "depth-101", "depth-1000", "depth-100000", "duplicate-key", "lone-surrogate"],
)  # fmt: skip
def test_bad_json_is_one_line_naming_the_file(tmp_path, data, words):
    path = _file(tmp_path, data)
    start = time.perf_counter()
    with pytest.raises(InputFileError) as info:
        load_json(path, "scene")
    assert time.perf_counter() - start < 1.0
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert words in message, message


def test_paths_that_are_not_regular_files(tmp_path):
    os.mkfifo(tmp_path / "fifo")
    cases = {
        tmp_path / "fifo": "not a regular file",
        "/dev/zero": "not a regular file",
        tmp_path: "is a folder",
        tmp_path / "none.json": "cannot read the scene file (no such file)",
    }
    for path, words in cases.items():
        start = time.perf_counter()
        with pytest.raises(InputFileError) as info:
            load_json(path, "scene")
        assert str(info.value).startswith(f"{path}: ") and words in str(info.value)
        assert time.perf_counter() - start < 1.0


def test_a_nul_byte_in_the_name(tmp_path):
    """os.stat raises ValueError, not OSError, for such a name (found by tests/test_fuzz.py)."""
    with pytest.raises(InputFileError, match=r"not a file name \(embedded null byte\)"):
        load_json(str(tmp_path / "a\x00b.json"), "scene")


def test_size_cap_is_the_kinds(tmp_path, monkeypatch):
    from phongfit import _files

    monkeypatch.setitem(_files.MAX_BYTES, "scene", 100)
    path = _file(tmp_path, b'{"a": "' + b"x" * 200 + b'"}')
    with pytest.raises(InputFileError, match="more than the 100 bytes limit for a scene file"):
        load_json(path, "scene")
    assert load_json(path, "text") == {"a": "x" * 200}


def test_many_small_arrays_read_in_linear_time(tmp_path):
    """The collector is off while decoding: a file of many small containers does
    not run it over and over (with it, 2M empty lists take seconds)."""
    n = 2_000_000
    path = _file(tmp_path, b"[" + b"[]," * (n - 1) + b"[]]")
    start = time.perf_counter()
    assert len(load_json(path, "scene")) == n
    assert time.perf_counter() - start < 5.0
