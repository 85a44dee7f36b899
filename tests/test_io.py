"""Atomic writes and CSV logs."""

from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest
import torch

from physafe import io as pio
from physafe.io import (
    append_csv_row,
    atomic_torch_save,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    read_csv_rows,
)


def _entries(directory):
    return sorted(p.name for p in directory.iterdir())


def test_atomic_write_text_and_bytes(tmp_path):
    path = tmp_path / "a" / "b" / "out.txt"  # parents are created
    assert atomic_write_text(path, "héllo\nworld\n") == path
    assert path.read_text(encoding="utf-8") == "héllo\nworld\n"
    atomic_write_text(path, "second")
    assert path.read_text() == "second"
    atomic_write_bytes(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"
    assert _entries(path.parent) == ["out.txt"]


def test_new_file_gets_normal_permissions_and_existing_mode_is_kept(tmp_path):
    path = tmp_path / "f.txt"
    atomic_write_text(path, "x")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    os.chmod(path, 0o640)
    atomic_write_text(path, "y")
    assert stat.S_IMODE(path.stat().st_mode) == 0o640


def test_atomic_write_json(tmp_path):
    obj = {"z": 1, "a": [1.5, None], "arr": np.arange(3), "x": np.float32(0.5),
           "t": torch.tensor([1.0, 2.0]), "p": tmp_path / "q"}
    path = atomic_write_json(tmp_path / "m.json", obj)
    text = path.read_text()
    assert text.endswith("\n") and '\n  "z": 1' in text  # indent 2
    loaded = json.loads(text)
    assert list(loaded) == ["z", "a", "arr", "x", "t", "p"]  # insertion order
    assert loaded["arr"] == [0, 1, 2] and loaded["x"] == 0.5 and loaded["t"] == [1.0, 2.0]
    assert loaded["p"] == str(tmp_path / "q")
    with pytest.raises(TypeError):
        atomic_write_json(tmp_path / "bad.json", {"o": object()})
    assert _entries(tmp_path) == ["m.json"]


def test_atomic_torch_save(tmp_path):
    state = {"w": torch.arange(4.0), "step": 3}
    path = atomic_torch_save(state, tmp_path / "ckpt.pt")
    loaded = torch.load(path)
    assert torch.equal(loaded["w"], state["w"]) and loaded["step"] == 3
    assert _entries(tmp_path) == ["ckpt.pt"]


@pytest.mark.parametrize("write", [
    lambda p: atomic_write_text(p, "new"),
    lambda p: atomic_write_bytes(p, b"new"),
    lambda p: atomic_write_json(p, {"new": 1}),
    lambda p: atomic_torch_save({"new": 1}, p),
])
def test_crash_before_replace_keeps_old_file_and_leaves_no_temp(tmp_path, monkeypatch, write):
    path = tmp_path / "file"
    path.write_text("old content")

    def crash(src, dst):
        raise OSError("simulated crash")

    monkeypatch.setattr(pio.os, "replace", crash)
    with pytest.raises(OSError, match="simulated crash"):
        write(path)
    assert path.read_text() == "old content"
    assert _entries(tmp_path) == ["file"]


def test_crash_mid_write_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / "ckpt.pt"
    atomic_torch_save({"v": 1}, path)

    def torn_save(obj, f):
        f.write(b"partial bytes")
        raise KeyboardInterrupt  # e.g. Ctrl-C in the middle of torch.save

    monkeypatch.setattr(torch, "save", torn_save)
    with pytest.raises(KeyboardInterrupt):
        atomic_torch_save({"v": 2}, path)
    monkeypatch.undo()
    assert torch.load(path) == {"v": 1}
    assert _entries(tmp_path) == ["ckpt.pt"]


def test_crash_on_a_new_file_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(pio.os, "fsync", lambda fd: (_ for _ in ()).throw(OSError("disk")))
    with pytest.raises(OSError, match="disk"):
        atomic_write_text(tmp_path / "new.txt", "x")
    assert _entries(tmp_path) == []


def test_append_csv_row_writes_header_once(tmp_path):
    path = tmp_path / "logs" / "metrics.csv"
    append_csv_row(path, {"step": 1, "loss": 0.5, "tag": "a"})
    append_csv_row(path, {"step": 2, "loss": 0.25, "tag": "b"})
    assert path.read_text() == "step,loss,tag\n1,0.5,a\n2,0.25,b\n"
    assert read_csv_rows(path) == [{"step": 1.0, "loss": 0.5, "tag": "a"},
                                   {"step": 2.0, "loss": 0.25, "tag": "b"}]


def test_append_csv_row_extends_an_older_header(tmp_path):
    # A run logged before a column existed resumes: the header grows, old rows get blanks.
    path = tmp_path / "progress.csv"
    path.write_text("step,loss\n1,0.5\n2,0.25\n")
    append_csv_row(path, {"step": 3, "loss": 0.1, "kl": 0.01}, extend_header=True)
    assert path.read_text() == "step,loss,kl\n1,0.5,\n2,0.25,\n3,0.1,0.01\n"
    append_csv_row(path, {"step": 4, "kl": 0.02}, extend_header=True)  # no change needed
    assert path.read_text().splitlines()[-1] == "4,,0.02"
    assert _entries(tmp_path) == ["progress.csv"]  # no temporary file left behind


def test_append_csv_row_missing_and_extra_keys(tmp_path):
    path = tmp_path / "m.csv"
    append_csv_row(path, {"step": 1, "loss": 0.5})
    append_csv_row(path, {"step": 2})  # missing column -> empty cell
    append_csv_row(path, {"loss": 0.1, "step": 3})  # any order
    with pytest.raises(ValueError, match=r"\['kl'\] that are not in the header"):
        append_csv_row(path, {"step": 4, "kl": 0.01})
    rows = read_csv_rows(path)
    assert rows == [{"step": 1.0, "loss": 0.5}, {"step": 2.0, "loss": None},
                    {"step": 3.0, "loss": 0.1}]
    with pytest.raises(ValueError, match="empty row"):
        append_csv_row(path, {})


def test_append_csv_row_values(tmp_path):
    path = tmp_path / "v.csv"
    x = 0.1 + 0.2
    append_csv_row(path, {"a": x, "b": np.float64(1e-12), "c": torch.tensor(2.5),
                          "d": float("nan"), "e": "x, y", "f": None, "g": True})
    (row,) = read_csv_rows(path)
    assert row["a"] == x and row["b"] == 1e-12 and row["c"] == 2.5  # exact round trip
    assert math.isnan(row["d"]) and row["e"] == "x, y" and row["f"] is None
    assert row["g"] == "True"


def test_torn_last_row_is_ignored_and_dropped(tmp_path):
    path = tmp_path / "m.csv"
    append_csv_row(path, {"step": 1, "loss": 0.5})
    with open(path, "a") as f:
        f.write("2,0.2")  # a kill in the middle of a row
    assert read_csv_rows(path) == [{"step": 1.0, "loss": 0.5}]
    append_csv_row(path, {"step": 3, "loss": 0.3})
    assert path.read_text() == "step,loss\n1,0.5\n3,0.3\n"


def test_torn_header_starts_over(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("ste")
    append_csv_row(path, {"step": 1})
    assert path.read_text() == "step\n1\n"


def test_empty_existing_file_gets_a_header(tmp_path):
    path = tmp_path / "m.csv"
    path.touch()
    append_csv_row(path, {"a": 1})
    assert read_csv_rows(path) == [{"a": 1.0}]


def test_long_torn_row_is_dropped(tmp_path):
    path = tmp_path / "m.csv"
    append_csv_row(path, {"note": "a"})
    with open(path, "a") as f:
        f.write("x" * 10_000)  # longer than one backwards-read chunk
    append_csv_row(path, {"note": "b"})
    assert read_csv_rows(path) == [{"note": "a"}, {"note": "b"}]
