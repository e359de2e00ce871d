"""Read and validate NGSIM vehicle trajectories into one columnar frames table.

Two formats are accepted (docs/design.md, "Data formats the reader must accept"):

* **native** -- the I-80 ``trajectories-0400-0415.txt`` files and their siblings: no header,
  18 columns separated by runs of spaces, tabs or single spaces, in the order of
  :data:`NATIVE_FIELDS`.
* **csv** -- the combined all-sites file with a header line holding (at least) the same
  field names plus ``Location``; header names match case-insensitively (the real file spells
  ``v_length``), extra columns are ignored, and rows are kept only for one location
  (default ``i-80``).  A file whose header has no ``Location`` column is read whole.

Either may be gzip-compressed (suffix ``.gz``).  A file is *csv* when its first non-blank
line is not all numbers and names ``Vehicle_ID``; otherwise it is *native*.

Files are read in blocks of whole lines (about ``chunksize`` lines each) and parsed by
pyarrow into numpy columns, so a multi-gigabyte file never sits in memory as Python
objects; only the requested columns of the kept rows accumulate.  Bad input raises
:class:`~mergeirl.errors.InputError` with one line naming the file, the line (and column)
and what is wrong.
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import sys
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

import numba
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from mergeirl.errors import InputError

#: The 18 columns of the native format, in file order (NGSIM I-80 data dictionary).
NATIVE_FIELDS = ("Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
                 "Global_X", "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc",
                 "Lane_ID", "Preceding", "Following", "Space_Headway", "Time_Headway")
#: The frames table's column names, one per native field, in the same order.
COLUMNS = ("vehicle", "frame", "total_frames", "global_time", "local_x", "local_y", "global_x",
           "global_y", "length", "width", "v_class", "vel", "acc", "lane", "preceding",
           "following", "space_headway", "time_headway")
#: Columns held as int64 (ids, frames, lane); every other column is float64.
INT_COLUMNS = frozenset({"vehicle", "frame", "total_frames", "lane", "preceding", "following"})
FIELD_OF = dict(zip(COLUMNS, NATIVE_FIELDS, strict=True))
LOCATION_FIELD = "Location"
#: Milliseconds per frame (NGSIM frames are 0.1 s apart); used to tell periods apart.
FRAME_MS = 100.0
#: Vehicle ids of the i-th source become ``i * ID_STRIDE + id`` (see :func:`read_frames`).
ID_STRIDE = 10**6
_MAX_FIRST_LINE = 1 << 20
_MAX_PERIODS = 16
_PERIOD_GAP_S = 60.0


@dataclass(frozen=True)
class ReadStats:
    """What :func:`read_frames` read.

    ``rows_read`` counts the data rows kept (for csv: rows of the location) before
    duplicates are dropped; ``rows_scanned`` counts every data row in the files;
    ``duplicates_dropped`` the rows whose (vehicle, frame) pair was already seen, of which
    ``duplicates_differing`` were not exact copies of the kept row.  ``files``, ``formats``
    (``"native"`` / ``"csv"``) and ``periods`` (recording periods found) are per file.
    """

    rows_read: int
    duplicates_dropped: int
    files: tuple[str, ...]
    formats: tuple[str, ...]
    rows_scanned: int = 0
    duplicates_differing: int = 0
    periods: tuple[int, ...] = ()
    location: str | None = None
    id_stride: int = 0

    @property
    def rows(self) -> int:
        """Rows in the frames table (read minus duplicates)."""
        return self.rows_read - self.duplicates_dropped

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


# --------------------------------------------------------------------------------------------
# whitespace-separated text -> the wanted fields, single-space separated, for pyarrow's parser
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _squeeze(src: np.ndarray, out: np.ndarray, keep: np.ndarray
             ) -> tuple[int, int]:  # pragma: no cover - compiled
    """Copy the fields ``keep[i]`` of every line of ``src`` to ``out``, one space apart.

    Fields are separated by runs of blanks (space, tab, CR, VT, FF); blank lines are left
    out.  Returns (bytes written, 0-based index of the first line whose field count is not
    ``keep.size``, or -1).
    """
    n_fields = keep.size
    n = 0
    line = 0
    field = 0  # fields started on this line
    in_field = False
    wrote = False  # a kept field already written on this line
    for i in range(src.size):
        c = src[i]
        if c == 32 or c == 9 or c == 13 or c == 11 or c == 12:
            in_field = False
        elif c == 10:
            if field != 0:
                if field != n_fields:
                    return n, line
                out[n] = 10
                n += 1
            line += 1
            field = 0
            in_field = False
            wrote = False
        else:
            if not in_field:
                in_field = True
                field += 1
                if field <= n_fields and keep[field - 1]:
                    if wrote:
                        out[n] = 32
                        n += 1
                    wrote = True
            if field <= n_fields and keep[field - 1]:
                out[n] = c
                n += 1
    if field != 0 and field != n_fields:
        return n, line
    return n, -1


def _squeezed(block: bytes, keep: np.ndarray) -> tuple[pa.Buffer, int]:
    """(the kept fields of ``block`` as single-space separated text, first bad line or -1)."""
    src = np.frombuffer(block, dtype=np.uint8)
    out = np.empty(src.size + 1, dtype=np.uint8)
    n, bad = _squeeze(src, out, keep)
    return pa.py_buffer(out[:n]), bad


# --------------------------------------------------------------------------------------------
# opening files and cutting them into blocks of whole lines
# --------------------------------------------------------------------------------------------
def _open(path: Path) -> tuple[IO[bytes], IO[bytes]]:
    """(raw file, decompressed stream); the raw file's position drives the progress bar."""
    raw = open(path, "rb")  # noqa: SIM115 - closed by the caller
    if path.suffix.lower() == ".gz":
        return raw, gzip.GzipFile(fileobj=raw, mode="rb")  # type: ignore[return-value]
    return raw, raw


def _first_line(path: Path, stream: IO[bytes]) -> tuple[bytes, int]:
    """The first non-blank line and its 1-based number; InputError on an empty file."""
    n = 0
    while True:
        line = stream.readline(_MAX_FIRST_LINE)
        n += 1
        if not line:
            raise InputError(f"{path}: empty file (no data lines)")
        if len(line) >= _MAX_FIRST_LINE and not line.endswith(b"\n"):
            raise InputError(f"{path}: line {n}: longer than 1 MiB; not an NGSIM text file")
        if n == 1 and line.startswith(b"\xef\xbb\xbf"):  # a UTF-8 byte-order mark
            line = line[3:]
        if line.strip():
            return line, n


def _blocks(stream: IO[bytes], block_bytes: int, carry: bytes, line: int
            ) -> Iterator[tuple[bytes, int]]:
    """Blocks of whole lines and the 1-based number of each block's first line."""
    while True:
        data = stream.read(block_bytes)
        if not data:
            if carry and not carry.isspace():
                yield carry, line
            return
        buf = carry + data
        cut = buf.rfind(b"\n")
        if cut < 0:
            carry = buf
            continue
        block, carry = buf[:cut + 1], buf[cut + 1:]
        if not block.isspace():
            yield block, line
        line += block.count(b"\n")


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _show(token: str) -> str:
    return repr(token if len(token) <= 40 else token[:37] + "...")


# --------------------------------------------------------------------------------------------
# per-format layout: which fields to convert and how a bad line is described
# --------------------------------------------------------------------------------------------
@dataclass
class _Layout:
    path: Path
    fmt: str  # "native" | "csv"
    names: list[str]  # the file's column names (native: NATIVE_FIELDS)
    wanted: dict[str, str]  # canonical column -> file column name
    delimiter: str  # csv only: "," or "\t"; "" = whitespace runs
    location_name: str | None  # csv only
    header_fields: int
    lower: dict[str, str]  # csv only: lower-case header name -> file column name

    @property
    def allow_missing(self) -> bool:
        # The combined csv marks missing values (e.g. "NA"); the native format has none.
        return self.fmt == "csv"

    def describe(self, block: bytes, line0: int) -> InputError | None:
        """The first bad line of a block, as the one-line error to raise (None if none)."""
        col_index = {name: i for i, name in enumerate(self.names)}
        checks = [(col_index[f], f, c in INT_COLUMNS) for c, f in self.wanted.items()]
        text = block.decode("utf-8", errors="replace").split("\n")
        for k, line in enumerate(text):
            if not line.strip():
                continue
            n = line0 + k
            if self.delimiter:
                fields = next(csv.reader([line.rstrip("\r")], delimiter=self.delimiter))
            else:
                fields = line.split()
            if len(fields) != self.header_fields:
                what = "columns" if self.fmt == "native" else "fields (as many as the header)"
                return InputError(f"{self.path}: line {n}: expected {self.header_fields} {what}, "
                                  f"found {len(fields)}")
            for i, field, integer in checks:
                msg = _bad_value(fields[i].strip(), integer, self.allow_missing)
                if msg:
                    return InputError(f"{self.path}: line {n}, column {field} (field {i + 1}): {msg}")
        return None


_CSV_NULLS = frozenset({"", "#N/A", "#N/A N/A", "#NA", "-1.#IND", "-1.#QNAN", "-NaN", "-nan",
                        "1.#IND", "1.#QNAN", "N/A", "NA", "NULL", "NaN", "n/a", "nan", "null"})


def _bad_value(token: str, integer: bool, allow_missing: bool) -> str | None:
    if allow_missing and token in _CSV_NULLS:
        return "missing value" if integer else None
    if not _is_number(token):
        return f"{_show(token)} is not a number"
    v = float(token)
    if not math.isfinite(v):
        if math.isnan(v) and allow_missing and not integer:
            return None
        return f"{_show(token)} is not a finite number"
    if integer and not v.is_integer():
        return f"{_show(token)} is not a whole number"
    return None


def _layout(path: Path, first: bytes, first_no: int, wanted: Sequence[str]) -> _Layout:
    text = first.decode("utf-8", errors="replace").lstrip("\ufeff").rstrip("\r\n")
    delimiter = "," if "," in text else ("\t" if "\t" in text else "")
    tokens = (next(csv.reader([text], delimiter=delimiter)) if delimiter else text.split())
    tokens = [t.strip() for t in tokens]
    is_header = not all(_is_number(t) for t in tokens) and any(
        t.lower() == "vehicle_id" for t in tokens)
    if not is_header:
        return _Layout(path, "native", list(NATIVE_FIELDS), {c: FIELD_OF[c] for c in wanted}, "",
                       None, len(NATIVE_FIELDS), {})
    # Unique names for pyarrow; the first spelling of a name wins.
    names: list[str] = []
    lower: dict[str, str] = {}
    for i, t in enumerate(tokens):
        name = t if t and t not in names else f"{t}__{i}"
        names.append(name)
        lower.setdefault(t.lower(), name)
    missing = [FIELD_OF[c] for c in wanted if FIELD_OF[c].lower() not in lower]
    if missing:
        raise InputError(f"{path}: line {first_no}: header lacks fields {missing}")
    return _Layout(path, "csv", names, {c: lower[FIELD_OF[c].lower()] for c in wanted}, delimiter,
                   lower.get(LOCATION_FIELD.lower()), len(tokens), lower)


# --------------------------------------------------------------------------------------------
# parsing one block
# --------------------------------------------------------------------------------------------
def _parse_block(lay: _Layout, block: bytes, line0: int, location: str
                 ) -> tuple[dict[str, np.ndarray], int, set[str]]:
    """(columns of the kept rows, data rows in the block, locations seen)."""
    types: dict[str, pa.DataType] = {f: pa.float64() for f in lay.wanted.values()}
    include = list(dict.fromkeys(lay.wanted.values()))
    if lay.location_name:
        types[lay.location_name] = pa.string()
        include.append(lay.location_name)
    if lay.delimiter:
        buf, delim, names = pa.py_buffer(block), lay.delimiter, lay.names
    else:
        # Only the wanted fields reach pyarrow: tokenizing is most of the parsing time.
        keep = np.array([name in include for name in lay.names])
        buf, bad = _squeezed(block, keep)
        if bad >= 0:
            raise _block_error(lay, block, line0, f"line {line0 + bad}: wrong number of fields")
        delim, names = " ", [name for name in lay.names if name in include]
    convert = pacsv.ConvertOptions(column_types=types, include_columns=include,
                                   strings_can_be_null=False)
    if not lay.allow_missing:
        convert.null_values = []
    if buf.size == 0:  # blank lines only
        return {c: np.zeros(0, np.int64 if c in INT_COLUMNS else np.float64)
                for c in lay.wanted}, 0, set()
    try:
        table = pacsv.read_csv(
            buf,
            read_options=pacsv.ReadOptions(column_names=names, block_size=1 << 22),
            parse_options=pacsv.ParseOptions(delimiter=delim, quote_char='"' if lay.delimiter
                                             else False, ignore_empty_lines=True),
            convert_options=convert)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise _block_error(lay, block, line0, str(exc)) from None
    n = table.num_rows
    seen: set[str] = set()
    if lay.location_name:
        loc = pc.utf8_lower(pc.utf8_trim_whitespace(table.column(lay.location_name)))
        keep = pc.fill_null(pc.equal(loc, location.strip().lower()), False)
        seen.update(str(v) for v in pc.unique(loc).to_pylist() if v is not None)
        table = table.filter(keep)
    cols: dict[str, np.ndarray] = {}
    for c, f in lay.wanted.items():
        arr = table.column(f).to_numpy()
        if c in INT_COLUMNS:
            as_int = arr.astype(np.int64)
            if not np.array_equal(as_int, arr):  # NaN, infinities, fractions
                raise _block_error(lay, block, line0, f"column {f}: values that are not whole numbers")
            cols[c] = as_int
        else:
            bad = np.isinf(arr) if lay.allow_missing else ~np.isfinite(arr)
            if bad.any():
                raise _block_error(lay, block, line0, f"column {f}: values that are not finite")
            cols[c] = arr
    return cols, n, seen


def _block_error(lay: _Layout, block: bytes, line0: int, fallback: str) -> InputError:
    err = lay.describe(block, line0)
    if err is not None:
        return err
    last = line0 + block.count(b"\n")
    return InputError(f"{lay.path}: lines {line0}-{last}: {' '.join(fallback.split())}")


# --------------------------------------------------------------------------------------------
# recording periods inside one csv file
# --------------------------------------------------------------------------------------------
def _periods(global_time: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Index of the recording period of each row (0 when the file is one period).

    The combined csv holds the three I-80 periods in one file, and each period numbers its
    vehicles and frames from 1 again.  Within a period Global_Time = t0 + 100 ms * Frame_ID,
    so t0 (rounded to seconds) names the period; periods are told apart by t0 values more
    than a minute apart.  If the times do not line up with the frames (more than a few such
    groups), the file is taken as one period.
    """
    t0 = np.round((global_time - FRAME_MS * frame) / 1000.0)
    t0 = np.where(np.isfinite(t0), t0, 0.0)
    uniq, inverse = np.unique(t0, return_inverse=True)
    breaks = np.diff(uniq) > _PERIOD_GAP_S
    if not breaks.any() or breaks.sum() + 1 > _MAX_PERIODS:
        return np.zeros(frame.size, dtype=np.int64)
    group = np.concatenate([[0], np.cumsum(breaks)]).astype(np.int64)
    return group[inverse.ravel()]


# --------------------------------------------------------------------------------------------
# the reader
# --------------------------------------------------------------------------------------------
def _read_file(path: Path, wanted: list[str], location: str, chunksize: int, bar: Any
               ) -> tuple[str, dict[str, np.ndarray], int, int]:
    """(format, columns of kept rows, rows scanned, periods) of one file."""
    raw, stream = _open(path)
    try:
        first, first_no = _first_line(path, stream)
        lay = _layout(path, first, first_no, wanted)
        if lay.fmt == "native":
            carry, line0 = first, first_no
        else:
            carry, line0 = b"", first_no + 1
            time_name = FIELD_OF["global_time"].lower()
            if "global_time" not in lay.wanted and time_name in lay.lower:
                lay.wanted["global_time"] = lay.lower[time_name]  # to tell periods apart
        block_bytes = int(min(64 << 20, max(1, chunksize) * max(len(first), 16)))
        parts: list[dict[str, np.ndarray]] = []
        scanned = 0
        seen: set[str] = set()
        pos = 0
        for block, start in _blocks(stream, block_bytes, carry, line0):
            cols, n, s = _parse_block(lay, block, start, location)
            scanned += n
            seen |= s
            if cols["vehicle"].size:
                parts.append(cols)
            now = raw.tell()
            bar.update(now - pos)
            pos = now
    except (OSError, EOFError, zlib.error) as exc:
        raise InputError(f"{path}: cannot read ({' '.join(str(exc).split())})") from None
    finally:
        stream.close()
        raw.close()
    if scanned == 0:
        raise InputError(f"{path}: empty file (no data lines)")
    if not parts:
        found = ", ".join(sorted(seen)[:10]) or "none"
        raise InputError(f"{path}: no rows for location {location!r} (locations found: {found})")
    cols = {c: _concat([p[c] for p in parts]) for c in parts[0]}
    del parts
    periods = 1
    if lay.fmt == "csv" and "global_time" in cols:
        period = _periods(cols["global_time"], cols["frame"])
        periods = int(period.max()) + 1
        cols["_period"] = period
    return lay.fmt, cols, scanned, periods


def read_frames(paths: Sequence[Path | str] | Path | str, *, location: str = "i-80",
                chunksize: int = 1_000_000, columns: Sequence[str] | None = None,
                progress: bool = False) -> tuple[pd.DataFrame, ReadStats]:
    """Read NGSIM files (native text or combined csv, plain or ``.gz``) into one table.

    The table has the canonical columns :data:`COLUMNS` (or ``columns``, a subset; vehicle
    and frame are always there), int64 for :data:`INT_COLUMNS` and float64 otherwise.  csv
    rows are kept only where Location equals ``location`` (case-insensitive).

    Vehicle ids are made unique across *sources*: every file is one source, except that a
    combined csv holding several recording periods (the three I-80 periods reuse vehicle
    ids and frame numbers) gives one source per period.  With more than one source, the
    k-th source's vehicle ids become ``k * 10**6 + id`` (a larger power of ten if ids need
    it; ``ReadStats.id_stride``), and its Preceding/Following ids likewise (0 stays "none").
    A single file with one period keeps its ids.

    Rows whose (vehicle, frame) pair was already seen are dropped (the first is kept) and
    counted in ``ReadStats.duplicates_dropped``.  Bad input raises InputError (one line:
    file, line/column, what is wrong).  ``chunksize`` is about the number of lines parsed
    at a time; ``progress`` shows a bar of bytes read on stderr.
    """
    from tqdm import tqdm

    if isinstance(paths, str | Path):
        paths = [paths]
    files = [Path(p) for p in paths]
    if not files:
        raise InputError("no input files given")
    wanted = list(COLUMNS) if columns is None else list(dict.fromkeys(["vehicle", "frame",
                                                                        *columns]))
    unknown = [c for c in wanted if c not in COLUMNS]
    if unknown:
        raise ValueError(f"read_frames: unknown columns {unknown}; choose from {list(COLUMNS)}")
    for p in files:
        if not p.is_file():
            raise InputError(f"{p}: file not found" if not p.exists() else f"{p}: not a file")
    total = sum(p.stat().st_size for p in files)
    formats: list[str] = []
    periods: list[int] = []
    parts: list[dict[str, np.ndarray]] = []
    scanned = 0
    with tqdm(total=total, unit="B", unit_scale=True, desc="read", file=sys.stderr,
              disable=None if progress else True, leave=False) as bar:
        for p in files:
            fmt, cols, n, per = _read_file(p, wanted, location, chunksize, bar)
            formats.append(fmt)
            periods.append(per)
            scanned += n
            parts.append(cols)
    # Sources: (file, period) pairs in reading order.
    source = _concat([
        (np.cumsum([0, *periods])[i] + cols.pop("_period", np.zeros(cols["vehicle"].size,
                                                                     dtype=np.int64)))
        for i, cols in enumerate(parts)])
    data = {c: _concat([cols[c] for cols in parts]) for c in wanted}
    del parts
    stride = 0
    if sum(periods) > 1:
        ids = [data[c] for c in ("vehicle", "preceding", "following") if c in data]
        biggest = max(int(np.abs(a).max()) if a.size else 0 for a in ids)
        stride = max(ID_STRIDE, 10 ** len(str(biggest)))
        offset = source * stride
        data["vehicle"] = data["vehicle"] + offset
        for c in ("preceding", "following"):
            if c in data:
                data[c] = np.where(data[c] != 0, data[c] + offset, 0)
    df = pd.DataFrame(data, copy=False)
    rows_read = len(df)
    dup, differing = _duplicates(df)
    n_dup = int(dup.sum())
    if n_dup:
        df = df.loc[~dup].reset_index(drop=True)
    stats = ReadStats(rows_read=rows_read, duplicates_dropped=n_dup,
                      files=tuple(str(p) for p in files), formats=tuple(formats),
                      rows_scanned=scanned, duplicates_differing=differing,
                      periods=tuple(periods),
                      location=location if "csv" in formats else None, id_stride=stride)
    return df, stats


def _concat(arrays: list[np.ndarray]) -> np.ndarray:
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


def _duplicates(df: pd.DataFrame) -> tuple[np.ndarray, int]:
    """(rows whose (vehicle, frame) pair appeared earlier, how many of them differ from
    the first row with that pair in some other column)."""
    v = df["vehicle"].to_numpy()
    f = df["frame"].to_numpy()
    n = v.size
    if n == 0:
        return np.zeros(0, dtype=bool), 0
    lo, hi = int(f.min()), int(f.max())
    span = hi - lo + 1
    if int(np.abs(v).max()) < (2**62) // span:
        key = v * span + (f - lo)
        if np.all(key[1:] > key[:-1]):  # NGSIM files come sorted by (vehicle, frame)
            return np.zeros(n, dtype=bool), 0
        order = np.argsort(key, kind="stable")
        same = np.concatenate([[False], key[order][1:] == key[order][:-1]])
    else:
        order = np.lexsort((f, v))
        vs, fs = v[order], f[order]
        same = np.concatenate([[False], (vs[1:] == vs[:-1]) & (fs[1:] == fs[:-1])])
    # A stable sort keeps repeated pairs in file order: the first of each run is kept.
    dup = np.zeros(n, dtype=bool)
    dup[order[same]] = True
    if not same.any():
        return dup, 0
    starts = np.flatnonzero(~same)
    first = order[starts[np.cumsum(~same) - 1]]
    rows, kept = order[same], first[same]
    differs = np.zeros(rows.size, dtype=bool)
    for c in df.columns:
        a = df[c].to_numpy()
        x, y = a[rows], a[kept]
        differs |= ~((x == y) | (pd.isna(x) & pd.isna(y)))
    return dup, int(differs.sum())


def write_native(path: Path | str, frames: pd.DataFrame) -> Path:
    """Write a frames table (canonical columns) as native NGSIM text, gzip if ``.gz``.

    Fields are separated by single spaces, no header; a small helper for tests and examples.
    """
    path = Path(path)
    missing = [c for c in COLUMNS if c not in frames.columns]
    if missing:
        raise ValueError(f"write_native: frames lack columns {missing}")
    out = io.StringIO()
    arr = [frames[c].to_numpy() for c in COLUMNS]
    fmt = " ".join("%d" if c in INT_COLUMNS else "%.3f" for c in COLUMNS)
    np.savetxt(out, np.column_stack(arr).astype(object), fmt=fmt)
    text = out.getvalue().encode()
    if path.suffix.lower() == ".gz":
        text = gzip.compress(text)
    path.write_bytes(text)
    return path
