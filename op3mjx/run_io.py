"""Run-directory I/O: atomic writes of JSON / CSV / binary files and of whole folders, JSON-safe conversion,
checks of output paths before work starts.

Every file is written to a temporary file in the same directory, flushed and fsynced, then moved into place
with `os.replace` (atomic on POSIX), so a process killed at any moment leaves either the previous complete
file or the new complete one, never a half-written file that parses as valid. A folder (`atomic_folder`) is
filled under a temporary name in the same parent and renamed into place when complete. `read_csv_checked`
reads a CSV back and repairs a row cut short (a file truncated by a full disk or an interrupted copy),
saying what it repaired.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import re
import shutil
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np


_TMP_NAME = re.compile(r"^\..+\.tmp\.(\d+)$")


def tmp_path_for(path: str | os.PathLike) -> Path:
    """The temporary sibling `.NAME.tmp.PID` that an atomic write of `path` goes through."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp.{os.getpid()}")


def pid_alive(pid: int) -> bool:
    """Whether process `pid` runs (a zombie, killed and not yet reaped, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
        return state not in ("Z", "X")
    except (OSError, IndexError):
        return True


def remove_stale_tmp_files(root: str | os.PathLike) -> list[Path]:
    """Deletes the `.NAME.tmp.PID` files under `root` whose writer is dead (killed mid-write); returns them."""
    removed = []
    for p in Path(root).rglob(".*.tmp.*"):
        m = _TMP_NAME.match(p.name)
        if m and p.is_file() and int(m.group(1)) != os.getpid() and not pid_alive(int(m.group(1))):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes `data` to `path` atomically (tmp file in the same directory + fsync + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_for(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    try:  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def check_writable_file(path: str | os.PathLike, what: str) -> Path:
    """`path` as a Path if a file can be written there (missing parent folders are fine: its writer makes
    them); ValueError naming `what` (e.g. "--video") if `path` is a folder, lies under a file, or its
    nearest existing folder is not writable. Nothing is created."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a folder, not a file path")
    if path.exists():
        if not os.access(path, os.W_OK):
            raise ValueError(f"{what} {path} is not writable")
        return path
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ValueError(f"{what} {path} cannot be written: {ancestor} is a file, not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path} cannot be written: no write permission in {ancestor}")
    return path


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, replace: bool = False) -> Iterator[Path]:
    """Yields an empty temporary folder (`.NAME.tmp.PID` beside `path`) to fill; when the block ends without
    an exception it becomes `path` by a rename, else it is deleted, so `path` is either untouched or
    complete. `path` must not exist, be an empty folder, or (with `replace`) be a folder that the new one
    replaces (moved aside first, deleted after the rename). ValueError if `path` is a file or a non-empty
    folder without `replace`. Parent folders are made, and removed again if the block fails. A temporary
    folder of a killed writer (dead PID) is removed."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not replace:
        raise ValueError(f"{path} is not empty")
    made = [p for p in reversed(path.parents) if not p.exists()]  # outermost first
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{path.name}.tmp.*"):
        m = _TMP_NAME.match(stale.name)
        if m and stale.is_dir() and not pid_alive(int(m.group(1))):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = tmp_path_for(path)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    old = path.with_name(f".{path.name}.old.{os.getpid()}") if path.is_dir() and any(path.iterdir()) else None
    try:
        if old is not None:
            os.replace(path, old)
        os.replace(tmp, path)  # onto a missing path or an empty folder: atomic
    except OSError:
        if old is not None and old.exists() and not path.exists():
            os.replace(old, path)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def jsonable(obj: Any) -> Any:
    """Plain JSON types: dataclasses -> dicts, tuples -> lists, numpy -> Python, non-finite floats -> None."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        obj = float(obj)
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str):
        return obj
    return repr(obj)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomic, strict JSON (NaN/inf are written as null)."""
    atomic_write_text(path, json.dumps(jsonable(obj), indent=2, allow_nan=False) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def write_csv(path: str | os.PathLike, columns: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> None:
    """Atomic CSV with a fixed header; missing or non-finite values are empty cells."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _cell(row.get(k)) for k in columns})
    atomic_write_text(path, buf.getvalue())


def read_csv(path: str | os.PathLike) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def read_csv_checked(path: str | os.PathLike) -> tuple[list[dict[str, str]], list[tuple[int | None, str]]]:
    """(rows, repairs) of a CSV that `write_csv` wrote. A row with fewer cells than the header keeps them and
    gets empty cells for the rest; in the last row of a file that does not end with a newline (cut
    mid-row), the last cell, possibly cut too, is emptied as well. A row with more cells than the header is
    dropped. `repairs`: (index in `rows` of the repaired row, None for a dropped one; a sentence saying
    what was done), in file order."""
    with open(path, newline="", encoding="utf-8") as f:
        text = f.read()
    lines = list(csv.reader(io.StringIO(text)))
    if not lines:
        return [], []
    header, body = lines[0], lines[1:]
    cut_last = bool(body) and not text.endswith("\n")
    rows: list[dict[str, str]] = []
    repairs: list[tuple[int | None, str]] = []
    for number, cells in enumerate(body, start=2):
        if len(cells) > len(header):
            repairs.append((None, f"line {number} has {len(cells)} cells for {len(header)} columns: dropped"))
            continue
        kept = cells[:-1] if cut_last and number == len(body) + 1 else cells
        if len(kept) < len(header):
            repairs.append((len(rows), f"line {number} was cut after {len(kept)} of {len(header)} cells: "
                                       f"{', '.join(header[len(kept):])} left empty"))
        rows.append({k: (kept[i] if i < len(kept) else "") for i, k in enumerate(header)})
    return rows, repairs


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return repr(v) if math.isfinite(v) else ""
    if isinstance(v, (np.integer, np.bool_)):
        return v.item()
    return v
