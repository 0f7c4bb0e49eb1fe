"""calib.textfile: a user's text file decoded in the encoding it was saved in."""

from __future__ import annotations

import codecs

import pytest

from calib.errors import StudyError
from calib.textfile import decode, read_text

TEXT = "moisture_pct;Bemerkung µ/°;小米\n18,7;ok;x\n"


@pytest.mark.parametrize("encoding, raw", [
    ("utf-8", TEXT.encode("utf-8")),
    ("utf-8-sig", codecs.BOM_UTF8 + TEXT.encode("utf-8")),
    ("utf-16", codecs.BOM_UTF16_LE + TEXT.encode("utf-16-le")),
    ("utf-16", codecs.BOM_UTF16_BE + TEXT.encode("utf-16-be")),
    ("utf-32", codecs.BOM_UTF32_LE + TEXT.encode("utf-32-le")),  # its mark starts with UTF-16 LE's
    ("utf-32", codecs.BOM_UTF32_BE + TEXT.encode("utf-32-be")),
])
def test_a_byte_order_mark_or_utf8_gives_the_text_back(encoding: str, raw: bytes) -> None:
    assert decode(raw) == (TEXT, encoding)


def test_bytes_that_are_not_utf8_are_windows_1252_then_latin1() -> None:
    text = "Bemerkung µ/° – €"
    assert decode(text.encode("cp1252")) == (text, "cp1252")
    assert decode(b"a\x81b") == ("a\x81b", "latin-1")  # 0x81 is undefined in cp1252


def test_newlines_of_any_system_are_one(tmp_path) -> None:
    path = tmp_path / "t.csv"
    path.write_bytes(b"a,b\r\n1,2\r3,4\n")
    assert read_text(path, "CSV file", "here") == "a,b\n1,2\n3,4\n"


def test_nul_bytes_without_a_mark_and_a_mark_the_bytes_break_are_one_line(tmp_path) -> None:
    path = tmp_path / "t.csv"
    path.write_bytes(b"PK\x03\x04\x00\x00")
    with pytest.raises(StudyError, match=r"^here: CSV file .*t.csv is not a text file \(it holds NUL bytes\); save it as CSV or text$"):
        read_text(path, "CSV file", "here")
    path.write_bytes(codecs.BOM_UTF8 + b"ok \xff")
    with pytest.raises(StudyError, match=r"^here: CSV file .* breaks the encoding its byte-order mark names \(utf-8\) at byte 3; save it again as UTF-8$"):
        read_text(path, "CSV file", "here")
    with pytest.raises(StudyError, match=r"^here: cannot read CSV file .*missing.csv"):
        read_text(tmp_path / "missing.csv", "CSV file", "here")
