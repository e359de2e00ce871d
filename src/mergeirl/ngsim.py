"""Read and validate NGSIM vehicle trajectories into one columnar frames table.

Two formats are accepted (docs/design.md, "Data formats the reader must accept"):

* **native** -- the I-80 ``trajectories-0400-0415.txt`` files and their siblings: no header,
  18 columns in the order of :data:`NATIVE_FIELDS`, separated by runs of spaces, tabs or
  single spaces, or by commas (a headerless comma-separated copy, as much public code
  writes them).
* **csv** -- the combined all-sites file with a header line holding (at least) the same
  field names plus ``Location``; header names match case-insensitively (the real file spells
  ``v_length``), extra columns are ignored, and rows are kept only for one location
  (default ``i-80``).  A file whose header has no ``Location`` column is read whole.

A UTF-8 byte-order mark, CRLF line ends, quoted fields and thousands separators inside
quoted numbers (``"6,042,061.69"``, as the NGSIM portal's export writes them) are read.
gzip, bzip2 and xz files are recognised by their first bytes, whatever their name.  A file
is *csv* when its first non-blank line is not all numbers and names ``Vehicle_ID``;
otherwise it is *native*.  What cannot be read is refused with what was found: another
delimiter (``;``), UTF-16, a zip archive, a header without ``Vehicle_ID``.

Files are read in blocks of whole lines (about ``chunksize`` lines each) and parsed by
pyarrow into numpy columns, so a multi-gigabyte file never sits in memory as Python
objects; only the requested columns of the kept rows accumulate.  Bad input raises
:class:`~mergeirl.errors.InputError` with one line naming the file, the line (and column)
and what is wrong.

Nothing is lost without a count: rows repeating a (vehicle, frame) pair are dropped and
counted (exact copies and differing ones apart), and :func:`read_frames` refuses input
where the differing ones are more than a small share, or where two sources hold the same
rows (see :func:`read_frames` for how recording periods are told apart).
"""

from __future__ import annotations

import bz2
import csv
import gzip
import io
import lzma
import math
import re
import sys
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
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
#: Rows repeating a (vehicle, frame) pair with other values are dropped up to this share of
#: the rows read (or :data:`DIFFERING_MIN` rows); more stop the read (likely cause named).
DIFFERING_SHARE = 0.01
DIFFERING_MIN = 10
#: Why rows are left out of the frames table (``ReadStats.dropped``).
READ_DROP_REASONS = ("exact_duplicates", "differing_duplicates", "other_location")
#: Ids and frame numbers must lie in 0 .. ID_LIMIT - 1 (NGSIM's are below 10**5); larger
#: ones are garbled fields, and could not be keyed with frames.
ID_LIMIT = 10**7
_ID_COLUMNS = ("vehicle", "frame", "preceding", "following")
_MAX_FIRST_LINE = 1 << 20
_MAX_PERIODS = 16
_PERIOD_GAP_S = 60.0
#: Global_Time - 100 ms * Frame_ID within this of its period's value is "on time".
_TIGHT_MS = 5000.0
_HELPERS = ("global_time", "total_frames")  # read, where the file has them, to tell periods apart
_THOUSANDS = r"^[+-]?[0-9]{1,3}(,[0-9]{3})+(\.[0-9]*)?([eE][+-]?[0-9]+)?$"
_THOUSANDS_RE = re.compile(_THOUSANDS)


@dataclass(frozen=True)
class ReadStats:
    """What :func:`read_frames` read.

    ``rows_read`` counts the data rows kept (for csv: rows of the location) before
    duplicates are dropped; ``rows_scanned`` counts every data row in the files;
    ``duplicates_dropped`` the rows whose (vehicle, frame) pair was already seen, of which
    ``duplicates_differing`` were not exact copies of the kept row.  ``files``, ``formats``
    (``"native"`` / ``"csv"``), ``periods`` (recording periods found) and ``periods_by``
    (what told them apart: ``"global_time"``, ``"file_order"`` or ``"none"``, one period
    because nothing contradicts it) are per file.  ``location`` is the location kept, None
    where no file has a Location column (the option did not apply).  ``own_leader`` counts
    rows whose Preceding was their own Vehicle_ID: kept, with Preceding 0 (no leader).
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
    periods_by: tuple[str, ...] = ()
    own_leader: int = 0

    @property
    def rows(self) -> int:
        """Rows in the frames table (read minus duplicates)."""
        return self.rows_read - self.duplicates_dropped

    @property
    def dropped(self) -> dict[str, int]:
        """Rows scanned but not in the table, by reason (:data:`READ_DROP_REASONS`); they
        add up to ``rows_scanned - rows``."""
        return {"exact_duplicates": self.duplicates_dropped - self.duplicates_differing,
                "differing_duplicates": self.duplicates_differing,
                "other_location": self.rows_scanned - self.rows_read}

    def to_dict(self) -> dict[str, Any]:
        d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}
        d["dropped"] = self.dropped
        return d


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
    """(raw file, decompressed stream); the raw file's position drives the progress bar.

    The compression is told by the first bytes, not the name (a gzip file saved without
    ``.gz`` is still read)."""
    raw = open(path, "rb")  # noqa: SIM115 - closed by the caller
    head = raw.read(8)
    raw.seek(0)
    if head.startswith(b"\x1f\x8b"):
        return raw, gzip.GzipFile(fileobj=raw, mode="rb")  # type: ignore[return-value]
    if head.startswith(b"BZh"):
        return raw, bz2.BZ2File(raw, mode="rb")  # type: ignore[return-value]
    if head.startswith(b"\xfd7zXZ\x00"):
        return raw, lzma.LZMAFile(raw, mode="rb")  # type: ignore[return-value]
    what = ("a zip archive (or an .xlsx workbook)" if head.startswith(b"PK\x03\x04") else
            "a parquet file" if head.startswith(b"PAR1") else None)
    if what:
        raw.close()
        raise InputError(f"{path}: {what}, not text; unpack it (or save it as csv) first")
    return raw, raw


def _first_line(path: Path, stream: IO[bytes]) -> tuple[bytes, int]:
    """The first non-blank line and its 1-based number; InputError on an empty file, or
    one that is not UTF-8 text (saying what it is)."""
    n = 0
    while True:
        line = stream.readline(_MAX_FIRST_LINE)
        n += 1
        if n == 1 and line.startswith((b"\xff\xfe", b"\xfe\xff")):
            raise InputError(f"{path}: encoded as UTF-16 (byte-order mark {line[:2].hex().upper()})"
                             f"; save it as UTF-8 text")
        if not line:
            raise InputError(f"{path}: empty file (no data lines)")
        if len(line) >= _MAX_FIRST_LINE and not line.endswith(b"\n"):
            raise InputError(f"{path}: line {n}: longer than 1 MiB; not an NGSIM text file")
        if n == 1 and line.startswith(b"\xef\xbb\xbf"):  # a UTF-8 byte-order mark
            line = line[3:]
        if b"\x00" in line:
            raise InputError(f"{path}: line {n}: holds NUL bytes: UTF-16 text without a "
                             f"byte-order mark, or not text; save it as UTF-8 text")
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


def _plain(token: str) -> str:
    """``token`` without thousands separators where it has them in the usual places."""
    return token.replace(",", "") if "," in token and _THOUSANDS_RE.match(token) else token


def _is_number(token: str) -> bool:
    try:
        float(_plain(token))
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
    delimiter: str  # "," or "\t"; "" = whitespace runs
    location_name: str | None  # csv only
    header_fields: int
    lower: dict[str, str] = field(default_factory=dict)  # lower-case name -> file column name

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
                what = ("fields (as many as the header)" if self.fmt == "csv" else
                        "comma-separated columns" if self.delimiter else "columns")
                return InputError(f"{self.path}: line {n}: expected {self.header_fields} {what}, "
                                  f"found {len(fields)}")
            for i, name, integer in checks:
                msg = _bad_value(fields[i].strip(), integer, self.allow_missing)
                if msg:
                    return InputError(f"{self.path}: line {n}, column {name} (field {i + 1}): {msg}")
        return None


_CSV_NULLS = frozenset({"", "#N/A", "#N/A N/A", "#NA", "-1.#IND", "-1.#QNAN", "-NaN", "-nan",
                        "1.#IND", "1.#QNAN", "N/A", "NA", "NULL", "NaN", "n/a", "nan", "null"})


def _bad_value(token: str, integer: bool, allow_missing: bool) -> str | None:
    if allow_missing and token in _CSV_NULLS:
        return "missing value" if integer else None
    if not _is_number(token):
        return f"{_show(token)} is not a number"
    v = float(_plain(token))
    if not math.isfinite(v):
        if math.isnan(v) and allow_missing and not integer:
            return None
        return f"{_show(token)} is not a finite number"
    if integer and not v.is_integer():
        return f"{_show(token)} is not a whole number"
    return None


def _split(text: str, delimiter: str) -> list[str]:
    tokens = next(csv.reader([text], delimiter=delimiter)) if delimiter else text.split()
    return [t.strip() for t in tokens]


def _layout(path: Path, first: bytes, first_no: int, wanted: Sequence[str]) -> _Layout:
    try:
        text = first.decode("utf-8").lstrip("\ufeff").rstrip("\r\n")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: line {first_no}: not UTF-8 text (byte "
                         f"0x{first[exc.start]:02X} at position {exc.start + 1})") from None
    delimiter = "," if "," in text else ("\t" if "\t" in text else "")
    for other, name in ((";", "semicolons"), ("|", "vertical bars")):
        # e.g. a spreadsheet's export with ';' between fields and decimal commas
        if text.count(other) >= 3 and text.count(other) > text.count(delimiter or " "):
            raise InputError(f"{path}: line {first_no}: fields separated by {name} ({other!r}, "
                             f"{text.count(other) + 1} fields); NGSIM files are separated by "
                             f"commas or spaces: save it as csv with commas")
    tokens = _split(text, delimiter)
    numeric = [_is_number(t) for t in tokens]
    is_header = not all(numeric) and any(t.lower() == "vehicle_id" for t in tokens)
    if not is_header:
        if len(tokens) > 1 and not any(numeric):
            shown = ", ".join(_show(t) for t in tokens[:4])
            raise InputError(f"{path}: line {first_no}: a header line without a Vehicle_ID "
                             f"column (found {shown}, ...); a combined csv needs the NGSIM "
                             f"field names, a native file has no header")
        # Native: whitespace runs (tabs included), or commas in a headerless csv copy.
        return _Layout(path, "native", list(NATIVE_FIELDS), {c: FIELD_OF[c] for c in wanted},
                       "," if delimiter == "," else "", None, len(NATIVE_FIELDS))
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
_NULLS = pa.array(sorted(_CSV_NULLS))
_BLANK_LINE = re.compile(rb"(?m)^[ \t\r\f\v]+$\n?")


def _numbers(col: pa.ChunkedArray, allow_missing: bool) -> np.ndarray | None:
    """Quoted numbers (read as text) as float64, thousands separators removed; None when
    some value is not a number (the caller names it)."""
    s = pc.utf8_trim_whitespace(col)
    if allow_missing:
        s = pc.if_else(pc.is_in(s, value_set=_NULLS), pa.scalar(None, pa.string()), s)
    commas = pc.match_substring(s, ",")
    if pc.any(commas).as_py():
        if not pc.all(pc.or_kleene(pc.invert(commas),
                                   pc.match_substring_regex(s, _THOUSANDS))).as_py():
            return None
        s = pc.replace_substring(s, ",", "")
    try:
        out = pc.cast(s, pa.float64())
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return None
    return np.asarray(out.to_numpy(zero_copy_only=False), dtype=np.float64)


def _parse_block(lay: _Layout, block: bytes, line0: int, location: str
                 ) -> tuple[dict[str, np.ndarray], int, set[str]]:
    """(columns of the kept rows, data rows in the block, locations seen)."""
    # Quoted fields may hold thousands separators ("6,042,061.69"): read those as text.
    quoted = bool(lay.delimiter) and b'"' in block
    kind = pa.string() if quoted else pa.float64()
    types: dict[str, pa.DataType] = {f: kind for f in lay.wanted.values()}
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
    read = pacsv.ReadOptions(column_names=names, block_size=1 << 22)
    parse = pacsv.ParseOptions(delimiter=delim, quote_char='"' if lay.delimiter else False,
                               ignore_empty_lines=True)
    try:
        try:
            table = pacsv.read_csv(buf, read_options=read, parse_options=parse,
                                   convert_options=convert)
        except pa.ArrowInvalid:
            # pyarrow skips empty lines but not lines of blanks: drop those and try again
            if not lay.delimiter or not _BLANK_LINE.search(block):
                raise
            table = pacsv.read_csv(pa.py_buffer(_BLANK_LINE.sub(b"", block)), read_options=read,
                                   parse_options=parse, convert_options=convert)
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
        if quoted:
            num = _numbers(table.column(f), lay.allow_missing)
            if num is None:
                raise _block_error(lay, block, line0, f"column {f}: values that are not numbers")
            arr = num
        else:
            arr = table.column(f).to_numpy()
        if c in INT_COLUMNS:
            with np.errstate(invalid="ignore"):  # NaN or huge: refused just below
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
# telling the recording periods inside one file apart
# --------------------------------------------------------------------------------------------
def _time_periods(global_time: np.ndarray, frame: np.ndarray, vehicle: np.ndarray
                  ) -> tuple[np.ndarray, bool] | None:
    """(period of each row from Global_Time, whether the times are exact), or None where the
    times cannot tell the periods.

    Within a period Global_Time = t0 + 100 ms * Frame_ID, so t0 names the period (I-80's
    three periods are 45 and 15 minutes apart); periods are t0 values more than a minute
    apart.  A few rows off their period's t0 (a glitched time; up to 1% of the rows, at
    least 3) join the period holding the same vehicle nearest in frames -- they never make a
    period of their own.  More rows off it (times rounded, e.g. ``1.11343E+12`` from a
    spreadsheet, or garbled) or more than 16 periods: None.  The times are *exact* where
    every period's on-time rows give t0 within one frame (100 ms): then they are trusted
    over file order.
    """
    n = frame.size
    d = global_time - FRAME_MS * frame
    if n and np.all(np.isfinite(d)) and d.max() - d.min() <= _TIGHT_MS:
        # the usual file: one period, times on the frames
        return np.zeros(n, dtype=np.int64), bool(d.max() - d.min() < FRAME_MS)
    limit = max(3, n // 100)
    finite = np.isfinite(d)
    if not finite.any():  # a csv whose Global_Time is all missing
        return None
    t0 = np.round(d[finite] / 1000.0)
    uniq, inv, counts = np.unique(t0, return_inverse=True, return_counts=True)
    group = np.concatenate([[0], np.cumsum(np.diff(uniq) > _PERIOD_GAP_S)]).astype(np.int64)
    rows_in = np.bincount(group, weights=counts)
    big = np.flatnonzero(rows_in > limit)
    if big.size == 0 or big.size > _MAX_PERIODS:
        return None
    label = np.full(n, -1, dtype=np.int64)
    row_group = group[inv.ravel()]
    where = np.flatnonzero(finite)
    centre = np.zeros(big.size)
    exact = True
    for k, g in enumerate(big):
        rows = where[row_group == g]
        centre[k] = np.median(d[rows])
        on = rows[np.abs(d[rows] - centre[k]) <= _TIGHT_MS]
        label[on] = k
        exact &= bool(on.size and d[on].max() - d[on].min() < FRAME_MS)
    off = np.flatnonzero(label < 0)
    if off.size > limit:
        return None
    if big.size == 1:
        return np.zeros(n, dtype=np.int64), exact
    if off.size:
        label[off] = _nearest_period(vehicle, frame, label, off, d, centre)
    return label, exact


def _nearest_period(vehicle: np.ndarray, frame: np.ndarray, label: np.ndarray,
                    off: np.ndarray, d: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Period for the rows ``off``: the one holding the same vehicle nearest in frames, else
    the one whose t0 is nearest."""
    best = np.full(off.size, np.inf)
    out = np.argmin(np.abs(np.nan_to_num(d[off])[:, None] - centre[None, :]), axis=1)
    span = int(frame.max() - frame.min()) + 2
    if int(np.abs(vehicle).max()) >= (2**62) // span:
        return out
    for k in range(centre.size):
        rows = np.flatnonzero(label == k)
        key = np.sort(vehicle[rows] * span + (frame[rows] - frame.min()))
        q = vehicle[off] * span + (frame[off] - frame.min())
        pos = np.searchsorted(key, q)
        taken = key[np.minimum(pos, key.size - 1)] == q  # the pair is there: not this period
        for p in (np.minimum(pos, key.size - 1), np.maximum(pos - 1, 0)):
            same = (key[p] // span == vehicle[off]) & ~taken
            dist = np.where(same, np.abs(key[p] - q), np.inf)
            better = dist < best
            best[better], out[better] = dist[better], k
    return out


@numba.njit(cache=True)
def _restarts(vid: np.ndarray, frame: np.ndarray, total: np.ndarray, has_total: bool,
              max_periods: int) -> np.ndarray:  # pragma: no cover - compiled
    """Period of each row in file order: a new period starts where a vehicle already seen
    in the current one comes back at an earlier frame or with another Total_Frames."""
    m = vid.max() + 1 if vid.size else 0
    last_f = np.zeros(m, dtype=np.int64)
    last_t = np.zeros(m, dtype=np.int64)
    last_p = np.full(m, -1, dtype=np.int64)
    out = np.zeros(vid.size, dtype=np.int64)
    p = 0
    for i in range(vid.size):
        j = vid[i]
        if last_p[j] == p and (frame[i] < last_f[j] or (
                has_total and frame[i] != last_f[j] and total[i] != last_t[j])):
            p += 1
            if p >= max_periods:
                out[0] = -1
                return out
        out[i] = p
        last_f[j] = frame[i]
        last_t[j] = total[i]
        last_p[j] = p
    return out


def _order_periods(vehicle: np.ndarray, frame: np.ndarray, total: np.ndarray | None
                   ) -> np.ndarray | None:
    """Periods from file order (files holding one period after another, e.g. the native
    files joined into one): None unless 2 to 16 periods of similar size, no more of them
    than the most rows sharing one (vehicle, frame) pair (each period adds one; rows out of
    order within a period would make more), and each sharing at least a quarter of its
    (vehicle, frame) pairs with the next."""
    _, vid = np.unique(vehicle, return_inverse=True)
    vid = vid.ravel().astype(np.int64)
    span = int(frame.max() - frame.min()) + 1
    _, shared = np.unique(vid * span + (frame - frame.min()), return_counts=True)
    has_total = total is not None
    tot = total if total is not None else np.zeros(frame.size, dtype=np.int64)
    label = _restarts(vid, frame, tot, has_total, _MAX_PERIODS)
    if label.size == 0 or label[0] < 0:
        return None
    k = int(label.max()) + 1
    if not 2 <= k <= shared.max() or np.bincount(label).min() < label.size / (4 * k):
        return None
    # A true boundary is one the periods need: neighbours share many (vehicle, frame) pairs
    # (ids and frames start over); a row out of place would cut a period in two that share none.
    key = vid * span + (frame - frame.min())
    for p in range(k - 1):
        a, b = np.unique(key[label == p]), np.unique(key[label == p + 1])
        if np.intersect1d(a, b, assume_unique=True).size < max(2, min(a.size, b.size) / 4):
            return None
    return label


def _file_periods(cols: dict[str, np.ndarray], has_time: bool) -> tuple[np.ndarray, str, str]:
    """(period of each row, what told them apart: "global_time", "file_order" or "none",
    Global_Time: "exact", "rounded" (or garbled) or "absent").

    Global_Time first (see :func:`_time_periods`); exact times are final.  Where it is
    absent, rounded or cannot tell the periods, the file is one period (or Global_Time's
    periods) unless that makes more rows repeat a (vehicle, frame) pair with other values
    than :func:`read_frames` accepts; then the periods are the runs in file order after
    which vehicles start over (:func:`_order_periods`), if they resolve the repeats.
    Otherwise the first guess stands, and read_frames refuses the file.
    """
    v, f = cols["vehicle"], cols["frame"]
    allowed = _differing_allowed(v.size)
    guess, how, exact = np.zeros(v.size, dtype=np.int64), "none", False
    if has_time:
        by_time = _time_periods(cols["global_time"], f, v)
        if by_time is not None:
            (guess, exact), how = by_time, "global_time"
    time = "exact" if exact else "rounded" if has_time else "absent"
    if exact:  # repeats are then duplicates, whatever the order
        return guess, how, time
    _, differing = _duplicates(cols, v, guess if guess.any() else None)
    if differing <= allowed:
        return guess, how, time
    # Rounded times can look right on a short file yet merge periods: try file order too.
    label = _order_periods(v, f, cols.get("total_frames"))
    if label is not None and _duplicates(cols, v, label)[1] <= allowed:
        return label, "file_order", time
    return guess, how, time


def _differing_allowed(rows: int) -> int:
    return max(DIFFERING_MIN, int(DIFFERING_SHARE * rows))


# --------------------------------------------------------------------------------------------
# the reader
# --------------------------------------------------------------------------------------------
class _NoBar:
    def update(self, n: int) -> None:
        pass


@dataclass
class _File:
    fmt: str
    cols: dict[str, np.ndarray]
    scanned: int
    has_location: bool
    time: str  # Global_Time "present" | "absent" | "unread" (native, not yet needed)


def _read_file(path: Path, wanted: list[str], location: str, chunksize: int, bar: Any,
               native_helpers: bool = False) -> _File:
    """The wanted columns (and the helpers :data:`_HELPERS`, where the file has them; in a
    native file only with ``native_helpers``) of one file's kept rows."""
    raw, stream = _open(path)
    try:
        first, first_no = _first_line(path, stream)
        lay = _layout(path, first, first_no, wanted)
        if lay.fmt == "native":
            carry, line0 = first, first_no
        else:
            carry, line0 = b"", first_no + 1
        for c in _HELPERS:  # to tell recording periods apart
            name = FIELD_OF[c].lower()
            if c not in lay.wanted and (native_helpers if lay.fmt == "native" else
                                        name in lay.lower):
                lay.wanted[c] = FIELD_OF[c] if lay.fmt == "native" else lay.lower[name]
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
    except (OSError, EOFError, zlib.error, lzma.LZMAError) as exc:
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
    for c in _ID_COLUMNS:
        if c in cols:
            bad = np.flatnonzero((cols[c] < 0) | (cols[c] >= ID_LIMIT))
            if bad.size:
                raise InputError(f"{path}: column {lay.wanted[c]}: {cols[c][bad[0]]} (in row "
                                 f"{bad[0] + 1} of those read) is not an id or frame number (0 to "
                                 f"{ID_LIMIT - 1:,})")
    return _File(lay.fmt, cols, scanned, lay.location_name is not None,
                 "present" if "global_time" in lay.wanted else
                 "unread" if lay.fmt == "native" else "absent")


def read_frames(paths: Sequence[Path | str] | Path | str, *, location: str = "i-80",
                chunksize: int = 1_000_000, columns: Sequence[str] | None = None,
                progress: bool = False) -> tuple[pd.DataFrame, ReadStats]:
    """Read NGSIM files (native text or combined csv, plain or compressed) into one table.

    The table has the canonical columns :data:`COLUMNS` (or ``columns``, a subset; vehicle
    and frame are always there), int64 for :data:`INT_COLUMNS` and float64 otherwise.  csv
    rows are kept only where Location equals ``location`` (case-insensitive).

    Vehicle ids are made unique across *sources*: every file is one source, except that a
    file holding several recording periods (the combined csv holds I-80's three; the
    periods reuse vehicle ids and frame numbers) gives one source per period.  Periods are
    told apart by Global_Time (t0 = Global_Time - 100 ms * Frame_ID), or, where it is
    absent or rounded, by file order: a vehicle seen in the current period coming back at
    an earlier frame or with another Total_Frames starts the next (``ReadStats.periods_by``).
    With more than one source, the k-th source's vehicle ids become ``k * 10**6 + id`` (a
    larger power of ten if ids need it; ``ReadStats.id_stride``), and its Preceding/Following
    ids likewise (0 stays "none").  A single file with one period keeps its ids.  A
    Preceding naming the row's own vehicle becomes 0 (no leader; ``ReadStats.own_leader``).

    Rows whose (vehicle, frame) pair was already seen are dropped (the first is kept) and
    counted (``ReadStats.dropped``: exact copies and differing ones apart).  InputError
    where more than 1% of the rows (and more than 10) differ from the row they repeat --
    periods that could not be told apart, say so with the likely cause -- and where two
    sources hold the same rows (the same input given twice).  Bad input raises InputError
    (one line: file, line/column, what is wrong).  ``chunksize`` is about the number of
    lines parsed at a time; ``progress`` shows a bar of bytes read on stderr.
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
    read: list[_File] = []
    with tqdm(total=total, unit="B", unit_scale=True, desc="read", file=sys.stderr,
              disable=None if progress else True, leave=False) as bar:
        for p in files:
            r = _read_file(p, wanted, location, chunksize, bar)
            if r.time == "unread" and _duplicates(r.cols, r.cols["vehicle"])[1] > \
                    _differing_allowed(r.cols["vehicle"].size):
                # Native files are read without Global_Time and Total_Frames unless asked
                # for (the parsing time): read again with them where periods may need them.
                r = _read_file(p, wanted, location, chunksize, _NoBar(), native_helpers=True)
            read.append(r)
    formats = [r.fmt for r in read]
    applied = any(r.has_location for r in read)
    labels, periods_by, times = [], [], []
    for r in read:
        lab, how, time = _file_periods(r.cols, r.time == "present")
        labels.append(lab)
        periods_by.append(how)
        times.append(time)
    periods = [int(lab.max()) + 1 for lab in labels]
    # Sources: (file, period) pairs in reading order.
    first_source = np.cumsum([0, *periods])
    source = _concat([first_source[i] + lab for i, lab in enumerate(labels)])
    file_of = np.repeat(np.arange(len(files)), periods)
    data = {c: _concat([r.cols[c] for r in read]) for c in wanted}
    scanned = sum(r.scanned for r in read)
    del read, labels
    _check_repeated_sources(data, source, file_of, files)
    own_leader = 0
    if "preceding" in data:
        # A vehicle named as its own leader would give relvel 0: it has none (0), counted.
        own = data["preceding"] == data["vehicle"]
        own_leader = int(own.sum())
        if own_leader:
            data["preceding"] = np.where(own, 0, data["preceding"])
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
    rows_read = data["vehicle"].size
    dup, differing = _duplicates(data, data["vehicle"])
    if differing > _differing_allowed(rows_read):
        raise _differing_error(differing, dup, file_of[source], files, times)
    n_dup = int(dup.sum())
    df = pd.DataFrame(data, copy=False)
    if n_dup:
        df = df.loc[~dup].reset_index(drop=True)
    stats = ReadStats(rows_read=rows_read, duplicates_dropped=n_dup,
                      files=tuple(str(p) for p in files), formats=tuple(formats),
                      rows_scanned=scanned, duplicates_differing=differing,
                      periods=tuple(periods), location=location if applied else None,
                      id_stride=stride, periods_by=tuple(periods_by), own_leader=own_leader)
    return df, stats


def _check_repeated_sources(data: dict[str, np.ndarray], source: np.ndarray,
                            file_of: np.ndarray, files: list[Path]) -> None:
    """InputError where two sources hold the same rows (the same input given twice)."""
    k = int(source.max()) + 1 if source.size else 0
    if k < 2:
        return
    # A fingerprint per source: its row count and the sums of every column.
    prints: list[np.ndarray] = [np.bincount(source, minlength=k).astype(np.float64)]
    for col in data.values():
        prints.append(np.bincount(source, weights=np.nan_to_num(col.astype(np.float64)),
                                  minlength=k))
    seen: dict[tuple[float, ...], int] = {}
    for src, fp in enumerate(zip(*prints, strict=True)):
        if fp in seen:
            fa, fb = files[file_of[seen[fp]]], files[file_of[src]]
            where = (f"{fb}: the same {int(fp[0]):,} rows as {fa}"
                     if file_of[seen[fp]] != file_of[src] else
                     f"{fb}: two recording periods hold the same {int(fp[0]):,} rows")
            raise InputError(f"{where}; the same input given twice? give each file once")
        seen[fp] = src


def _differing_error(differing: int, dup: np.ndarray, file_of_row: np.ndarray,
                     files: list[Path], times: list[str]) -> InputError:
    """The one line refusing repeats with other values: how many and the likely cause."""
    rows = dup.size
    worst = int(np.argmax(np.bincount(file_of_row[dup], minlength=len(files))))
    if times[worst] == "exact":
        cause = ("rows of other recordings mixed into the file, or vehicle ids reused "
                 "(Global_Time puts them in one period)")
    elif times[worst] == "absent":
        cause = ("several recording periods in one file that nothing tells apart (no "
                 "Global_Time column, rows not in period order)")
    else:
        cause = ("several recording periods in one file that nothing tells apart (Global_Time "
                 "rounded or garbled, as when a spreadsheet resaves 1113433136100 as "
                 "1.11343E+12; rows not in period order)")
    return InputError(f"{files[worst]}: {differing:,} of {rows:,} rows "
                      f"({100 * differing / rows:.1f}%) repeat a (vehicle, frame) pair with "
                      f"other values; likely cause: {cause}; give each period as its own file, "
                      f"or the file as downloaded")


def _concat(arrays: list[np.ndarray]) -> np.ndarray:
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


def _duplicates(cols: dict[str, np.ndarray], vehicle: np.ndarray,
                period: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """(rows whose (``vehicle``, frame) pair -- within ``period``, if given -- appeared
    earlier, how many of them differ from the first row with that pair in some column of
    ``cols``)."""
    v = vehicle
    f = cols["frame"]
    n = v.size
    if n == 0:
        return np.zeros(0, dtype=bool), 0
    lo, hi = int(f.min()), int(f.max())
    span = hi - lo + 1
    if period is not None:
        order = np.lexsort((f, v, period))
        ps, vs, fs = period[order], v[order], f[order]
        same = np.concatenate([[False], (ps[1:] == ps[:-1]) & (vs[1:] == vs[:-1])
                               & (fs[1:] == fs[:-1])])
    elif int(np.abs(v).max()) < (2**62) // span:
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
    for a in cols.values():
        x, y = a[rows], a[kept]
        if a.dtype.kind == "f":
            differs |= ~((x == y) | (np.isnan(x) & np.isnan(y)))
        else:
            differs |= x != y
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
