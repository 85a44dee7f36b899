"""File output that a kill can never leave half-written.

Whole-file writes go to a temporary file in the destination's directory, are flushed and
``fsync``-ed, then moved over the destination with :func:`os.replace` (atomic on POSIX and
Windows). A crash at any point leaves either the old file or the new one, never a mix, and
a failed write removes its temporary file.

CSV logs are appended row by row (not atomic, but flushed after every row); a row torn by
a kill is dropped by the next append and ignored by :func:`read_csv_rows`.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

_UMASK = os.umask(0)
os.umask(_UMASK)
_DEFAULT_MODE = 0o666 & ~_UMASK  # what open() would give a new file


def _fsync_dir(directory: Path) -> None:
    """Make a rename durable (best effort; not possible on every platform)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(f)`` on a temporary binary file, then move it to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        mode = path.stat().st_mode & 0o7777
    except FileNotFoundError:
        mode = _DEFAULT_MODE
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    return _atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (no newline translation); returns the path."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (for checkpoints); returns the path."""
    import torch

    return _atomic_write(path, lambda f: torch.save(obj, f))


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):  # NumPy arrays and scalars, torch tensors
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serializable")


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as JSON (indent 2, keys in insertion order) atomically.

    NumPy/torch values, paths and dataclasses are converted; returns the path.
    """
    text = json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n"
    return atomic_write_text(path, text)


def _drop_torn_tail(f: IO[bytes]) -> None:
    """Truncate a file opened ``rb+`` after its last newline (drops a row torn by a kill)."""
    end = f.seek(0, os.SEEK_END)
    pos = end
    chunk = 4096
    while pos > 0:
        start = max(0, pos - chunk)
        f.seek(start)
        block = f.read(pos - start)
        if pos == end and block.endswith(b"\n"):
            return
        cut = block.rfind(b"\n")
        if cut >= 0:
            f.truncate(start + cut + 1)
            return
        pos = start
    f.truncate(0)


def _extend_csv_header(path: Path, columns: list[str]) -> None:
    """Rewrite ``path`` atomically with the ``columns`` it lacks appended to its header."""
    with open(path, "rb+") as f:
        _drop_torn_tail(f)
        header = _read_header(f)
        if header is None:
            return
        missing = [c for c in columns if c not in header]
        if not missing:
            return
        f.seek(0)
        lines = f.read().decode("utf-8").splitlines()
    pad = "," * len(missing)
    body = [",".join(header + missing)] + [line + pad for line in lines[1:] if line]
    atomic_write_text(path, "\n".join(body) + "\n")


def _read_header(f: IO[bytes]) -> list[str] | None:
    f.seek(0)
    first = f.readline()
    if not first:
        return None
    return next(csv.reader([first.decode("utf-8")]))


def append_csv_row(path: str | os.PathLike, row: Mapping[str, Any],
                   extend_header: bool = False) -> Path:
    """Append ``row`` to the CSV file ``path``, writing the header if the file is new.

    The header is fixed by the first row; a later row may omit columns (left empty) but a
    key that is not in the header raises ``ValueError``, unless ``extend_header``: then the
    file is first rewritten atomically with the new columns appended to its header (earlier
    rows get empty cells), so a run logged by an older version can resume. The file is
    flushed after the row.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not row:
        raise ValueError("append_csv_row: empty row")
    if extend_header and path.exists():
        _extend_csv_header(path, [str(k) for k in row])
    with open(path, "ab+") as f:  # creates the file; "b+" so a torn tail can be cut
        _drop_torn_tail(f)
        header = _read_header(f)
        new_file = header is None
        if new_file:
            header = [str(k) for k in row]
        else:
            extra = [k for k in row if k not in header]
            if extra:
                raise ValueError(f"{path}: row has column(s) {extra} that are not in the "
                                 f"header {header}")
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=header, restval="", lineterminator="\n")
        if new_file:
            writer.writeheader()
        writer.writerow({k: _csv_cell(v) for k, v in row.items()})
        f.seek(0, os.SEEK_END)
        f.write(buf.getvalue().encode("utf-8"))
        f.flush()
    return path


def _csv_cell(value: Any) -> Any:
    if hasattr(value, "item") and callable(value.item):  # NumPy / torch scalars
        try:
            return value.item()
        except (ValueError, RuntimeError):
            return value
    return value


def _parse_cell(text: str) -> Any:
    if text == "":
        return None
    try:
        return float(text)
    except ValueError:
        return text


def read_csv_rows(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Rows of a CSV written by :func:`append_csv_row`, as dicts.

    Cells that parse as numbers are floats (``nan`` and ``inf`` included), empty cells are
    ``None``, everything else stays a string. A torn last line (no newline) is ignored.
    """
    text = Path(path).read_text(encoding="utf-8")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(io.StringIO(text))
    return [{k: _parse_cell(v) for k, v in r.items()} for r in reader]


__all__ = ["atomic_write_text", "atomic_write_bytes", "atomic_torch_save",
           "atomic_write_json", "append_csv_row", "read_csv_rows"]
