"""The one error mapping for the small input files (batch list, matrix, ground truth)."""

import os

import pytest

from ihn_cli.errors import InputError
from ihn_cli.textfiles import open_binary, read_text


def test_read_text_returns_the_file(tmp_path):
    p = tmp_path / "m.json"
    p.write_text("[[1,0,0],[0,1,0],[0,0,1]]", encoding="utf-8")
    assert read_text(p, "matrix file") == "[[1,0,0],[0,1,0],[0,0,1]]"
    with open_binary(p, "batch file") as f:
        assert f.read(2) == b"[["


@pytest.mark.parametrize("opener", [read_text, open_binary])
def test_missing_and_directory(tmp_path, opener):
    with pytest.raises(InputError) as e:
        opener(tmp_path / "nope.txt", "batch file")
    assert e.value.message == f"batch file not found: '{tmp_path / 'nope.txt'}'"
    with pytest.raises(InputError) as e:
        opener(tmp_path, "ground-truth list")
    assert e.value.message == f"ground-truth list '{tmp_path}' is a directory"


def test_not_utf8_names_the_byte(tmp_path):
    p = tmp_path / "gt.txt"
    p.write_bytes(b"1 0 0\n\xff")
    with pytest.raises(InputError) as e:
        read_text(p, "ground-truth file")
    assert e.value.message == f"cannot read ground-truth file '{p}': not UTF-8 text (byte 6)"


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files without read permission")
def test_permission_denied(tmp_path):
    p = tmp_path / "m.json"
    p.write_text("{}")
    p.chmod(0)
    with pytest.raises(InputError) as e:
        read_text(p, "matrix file")
    assert e.value.message == f"cannot read matrix file '{p}': Permission denied"
