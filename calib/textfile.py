"""Reading a user's text file (study YAML, lab CSV) in the encoding it was saved in.

Spreadsheets and editors save text in more than UTF-8: Excel's "CSV UTF-8"
starts with a byte-order mark, its "Unicode text" is UTF-16, and its plain
"CSV" on Windows is Windows-1252 (a header with "°" or "µ" then is not UTF-8).
:func:`read_text` decodes, in this order:

1. a byte-order mark: UTF-8, UTF-16 or UTF-32 as it says (the mark removed);
2. UTF-8;
3. Windows-1252, the one 8-bit code page that decodes where UTF-8 does not
   (a few bytes undefined in it are read as Latin-1).

Digits, signs, points, commas and semicolons are the same bytes in every
one of these, so numbers never depend on the choice; only the text of names
and headers does. :func:`decode` also says which rule applied.
"""

from __future__ import annotations

import codecs
from pathlib import Path

from calib.errors import StudyError

_BOMS = (
    (codecs.BOM_UTF32_LE, "utf-32"),  # before UTF-16 LE: its mark starts with the same two bytes
    (codecs.BOM_UTF32_BE, "utf-32"),
    (codecs.BOM_UTF8, "utf-8-sig"),
    (codecs.BOM_UTF16_LE, "utf-16"),
    (codecs.BOM_UTF16_BE, "utf-16"),
)


def _marked(raw: bytes) -> str | None:
    """The encoding ``raw``'s byte-order mark names, or None without one."""
    return next((encoding for bom, encoding in _BOMS if raw.startswith(bom)), None)


def decode(raw: bytes) -> tuple[str, str]:
    """(text, encoding) of ``raw`` by the rules of the module docstring.

    Raises:
        UnicodeDecodeError: a byte-order mark whose encoding the bytes then break.
    """
    marked = _marked(raw)
    if marked is not None:
        return raw.decode(marked), marked
    try:
        return raw.decode("utf-8"), "utf-8"
    except UnicodeDecodeError:
        pass
    try:
        return raw.decode("cp1252"), "cp1252"
    except UnicodeDecodeError:
        return raw.decode("latin-1"), "latin-1"


def is_file(path: Path) -> bool:
    """Whether ``path`` names a file; False, not OSError, for a name the system cannot look up (too long, say)."""
    return _looks(path, Path.is_file)


def is_dir(path: Path) -> bool:
    """Whether ``path`` names a folder; False, not OSError, for a name the system cannot look up."""
    return _looks(path, Path.is_dir)


def _looks(path: Path, test) -> bool:
    try:
        return test(path)
    except OSError:
        return False


def read_text(path: Path, what: str, where: str) -> str:
    """The text of ``path`` (``what``: "CSV file", "study file"), universal newlines.

    Raises:
        StudyError: one line, ``where`` first: the file cannot be read, holds
            NUL bytes without a byte-order mark (not a text file), or breaks the
            encoding its byte-order mark names.
    """
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise StudyError(f"{where}: cannot read {what} {path}: {exc.strerror or exc}") from exc
    if b"\x00" in raw and _marked(raw) is None:
        raise StudyError(f"{where}: {what} {path} is not a text file (it holds NUL bytes); save it as CSV or text")
    try:
        text, _ = decode(raw)
    except UnicodeDecodeError as exc:
        raise StudyError(f"{where}: {what} {path} breaks the encoding its byte-order mark names ({exc.encoding}) "
                         f"at byte {exc.start}; save it again as UTF-8") from exc
    return text.replace("\r\n", "\n").replace("\r", "\n")
