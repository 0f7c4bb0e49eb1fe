"""Seeded fuzzing of the study file and the lab CSVs: whatever a field or a cell holds, loading either works or
refuses in one line (StudyError), never another exception, and never writes a file.

Every field of `studies/quick.yaml` is replaced by each of a set of odd values (or deleted); then seeded random
edits of the two lab CSVs (cells, rows, separators, encodings). The seeds are fixed, so a failure names a case
that reproduces.
"""

from __future__ import annotations

import copy
import random
import shutil
from pathlib import Path
from typing import Any, Iterator

import pytest
import yaml

from calib.errors import StudyError
from calib.study import load_study
from tests.files import tree

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ROOT / "studies"

ODD = [None, "", "abc", -1, 0, 0.5, 1e308, float("nan"), [], {}, True, "1e3", "σ-ü", "x" * 300, [1, 2], {"a": 1},
       -1e-9, 10**30]
CELLS = ["", " ", "abc", "-1", "0", "1e999", "nan", "inf", "1,5", "1.234567", "σ", "12.0000001", "'3'", "1e-300",
         "+5", "0x10", "1_000"]


def paths(node: Any, at: tuple = ()) -> Iterator[tuple]:
    if isinstance(node, dict):
        for k, v in node.items():
            yield at + (k,)
            yield from paths(v, at + (k,))


def loads_or_refuses(path: Path, case: str) -> None:
    before = tree(path.parent)
    try:
        load_study(path)
    except StudyError as exc:
        assert "\n" not in str(exc), f"{case}: a message of several lines: {exc}"
    except Exception as exc:  # noqa: BLE001 - the point of the test
        pytest.fail(f"{case}: {type(exc).__name__}: {exc}")
    assert tree(path.parent) == before, f"{case}: loading wrote a file"


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    shutil.copytree(STUDIES / "data", tmp_path / "data")
    return tmp_path


@pytest.mark.slow  # about 1 000 loads: a minute or more on 2 cores
def test_every_study_field_given_an_odd_value_loads_or_refuses_in_one_line(folder: Path) -> None:
    base = yaml.safe_load((STUDIES / "quick.yaml").read_text())
    path = folder / "study.yaml"
    for at in list(paths(base)):
        for value in ODD + ["<deleted>"]:
            doc = copy.deepcopy(base)
            node = doc
            for k in at[:-1]:
                node = node[k]
            if value == "<deleted>":
                del node[at[-1]]
            else:
                node[at[-1]] = value
            path.write_text(yaml.safe_dump(doc, allow_unicode=True))
            loads_or_refuses(path, f"{'.'.join(map(str, at))} = {value!r:.40}")


def _edit(text: str, rng: random.Random) -> tuple[str, str]:
    lines = text.splitlines()
    if len(lines) < 2:
        return "as is", text
    op = rng.choice(["cell", "cell", "cell", "drop", "repeat", "empty", "header only", "semicolons", "blank",
                     "extra column", "trailing comma", "quoted", "tabs", "crlf", "bom"])
    if op == "cell":
        i = rng.randrange(len(lines))
        cells = lines[i].split(",")
        cells[rng.randrange(len(cells))] = rng.choice(CELLS)
        lines[i] = ",".join(cells)
    elif op == "drop":
        del lines[rng.randrange(1, len(lines))]
    elif op == "repeat":
        i = rng.randrange(1, len(lines))
        lines.insert(i, lines[i])
    elif op == "empty":
        lines = []
    elif op == "header only":
        lines = lines[:1]
    elif op == "semicolons":
        lines = [line.replace(",", ";") for line in lines]
        if rng.random() < 0.5:
            lines = [line.replace(".", ",") for line in lines]
    elif op == "blank":
        lines.insert(rng.randrange(len(lines) + 1), "")
    elif op == "extra column":
        lines = [line + ",x" for line in lines]
    elif op == "trailing comma":
        lines = [line + "," for line in lines]
    elif op == "quoted":
        lines = ['"' + line.replace(",", '","') + '"' for line in lines]
    elif op == "tabs":
        lines = [line.replace(",", "\t") for line in lines]
    elif op == "crlf":
        return op, "\r\n".join(lines)
    elif op == "bom":
        return op, "\ufeff" + "\n".join(lines)
    return op, "\n".join(lines)


@pytest.mark.parametrize("seed", range(2))
def test_lab_csvs_edited_at_random_load_or_refuse_in_one_line(folder: Path, seed: int) -> None:
    rng = random.Random(seed)
    doc = yaml.safe_load((STUDIES / "quick.yaml").read_text())
    doc["lab"] = {"materials": "m.csv", "shear_strength": "s.csv"}
    path = folder / "study.yaml"
    path.write_text(yaml.safe_dump(doc))
    texts = {name: (STUDIES / "data" / f"hulled_millet_{name}.csv").read_text() for name in ("materials", "shear_strength")}
    for n in range(100):
        edits = {}
        for which, text in texts.items():
            op = "-"
            if rng.random() < 0.6:
                op, text = _edit(text, rng)
                if rng.random() < 0.3:
                    op2, text = _edit(text, rng)
                    op += "+" + op2
            edits[which] = (op, text)
        (folder / "m.csv").write_text(edits["materials"][1], encoding="utf-8")
        (folder / "s.csv").write_text(edits["shear_strength"][1], encoding="utf-8")
        loads_or_refuses(path, f"seed {seed}, case {n}: materials {edits['materials'][0]}, "
                               f"shear_strength {edits['shear_strength'][0]}")
