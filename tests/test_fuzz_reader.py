"""Property-based fuzzing of the NGSIM reader (issue 17).

Small native and combined-csv files are generated from known recording periods, written in
the formats people have (separators, quoting, thousands separators, BOM, CRLF, blank lines,
compression with or without the suffix, column order and case, extra columns, another
location, rounded or absent Global_Time, duplicated and reordered rows) and then, in part of
the examples, damaged (a field garbled, dropped or added, a row repeated with other values or
out of place, the file or its compressed stream truncated).  Every variant must either be
read with exactly the expected frames (within the damage where there is one) or be refused
with a one-line :class:`~mergeirl.errors.InputError` naming the file; undamaged variants that
the reader can tell apart must be read.  A sample also goes through ``mergeirl extract``:
exit 0, or exit 2 with the same one line and no traceback.
"""

from __future__ import annotations

import bz2
import contextlib
import gzip
import io
import lzma
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from mergeirl import ngsim
from mergeirl.cli import main
from mergeirl.errors import InputError
from mergeirl.extract import READ_COLUMNS

T0 = 1113433136100  # I-80's 4:00 pm period, ms
EXTRA = ("O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement")
BIG = ("Global_Time", "Global_X", "Global_Y")  # fields the portal's export writes with commas
OUTCOMES: Counter[str] = Counter()


@dataclass(frozen=True)
class Spec:
    fmt: str  # native | csv
    periods: int
    vehicles: int
    frames: int
    apart_ms: int  # between the periods' t0
    sep: str  # native: single | aligned | tabs | commas
    quoting: str  # none | all | thousands (comma-separated files)
    case: str  # csv header: asis | lower | upper
    shuffle_columns: bool
    other_location: bool
    time: str  # exact | seconds | sig6 (a spreadsheet's 1.11343E+12) | absent (csv)
    order: str  # sorted | vehicles | frames | shuffle
    duplicates: int  # rows repeated right after themselves
    bom: bool
    crlf: bool
    blank_lines: bool
    compression: str  # none | gzip | gzip-nosuffix | bz2 | xz
    damage: str  # none | garble | drop_field | add_field | header | differing | misplaced |
    #               truncate
    garble: str
    seed: int
    cli: bool


@st.composite
def specs(draw: st.DrawFn) -> Spec:
    fmt = draw(st.sampled_from(["native", "csv"]))
    sep = draw(st.sampled_from(["single", "aligned", "tabs", "commas"])) if fmt == "native" else ","
    comma = fmt == "csv" or sep == "commas"
    return Spec(
        fmt=fmt,
        periods=draw(st.sampled_from([1, 1, 2])),
        vehicles=draw(st.integers(3, 4)),
        frames=draw(st.integers(4, 6)),
        apart_ms=draw(st.sampled_from([900_000, 3_600_000])),  # 15 minutes or an hour
        sep=sep,
        quoting=draw(st.sampled_from(["none", "all", "thousands"])) if comma else "none",
        case=draw(st.sampled_from(["asis", "lower", "upper"])),
        shuffle_columns=draw(st.booleans()),
        other_location=draw(st.booleans()),
        time=draw(st.sampled_from(["exact", "exact", "seconds", "sig6"]
                                  + (["absent"] if fmt == "csv" else []))),
        order=draw(st.sampled_from(["sorted", "vehicles", "frames", "shuffle"])),
        duplicates=draw(st.sampled_from([0, 0, 1, 2])),
        bom=draw(st.booleans()),
        crlf=draw(st.booleans()),
        blank_lines=draw(st.booleans()),
        compression=draw(st.sampled_from(["none", "none", "gzip", "gzip-nosuffix", "bz2", "xz"])),
        damage=draw(st.sampled_from(["none"] * 6 + ["garble", "garble", "drop_field", "add_field",
                                                     "header", "differing", "misplaced",
                                                     "truncate", "truncate"])),
        garble=draw(st.sampled_from(["x", "", "1..5", "--1", "1e400", "inf", "nan", "NA", "7",
                                     "0", "-3", "1,000", '"', "1 2", "12345678901", "2.5"])),
        seed=draw(st.integers(0, 2**16)),
        cli=draw(st.integers(0, 4)) == 0,
    )


# ----------------------------------------------------------------------------------------
# the data: known periods, one row per (vehicle, frame); local_x carries the period (a tag)
# ----------------------------------------------------------------------------------------
def period_rows(rng: np.random.Generator, k: int, spec: Spec, tag: int) -> list[dict]:
    rows = []
    for v in range(1, spec.vehicles + 1):
        for f in range(10, 10 + spec.frames):
            rows.append({
                "vehicle": v, "frame": f, "total_frames": spec.frames,
                "global_time": T0 + k * spec.apart_ms + 100 * f,
                "local_x": 60 + tag + round(float(rng.uniform(0, 0.9)), 3),
                "local_y": round(500 - 40 * v + 3 * (f - 10) + float(rng.uniform(0, 1)), 3),
                "global_x": round(6042000 + float(rng.uniform(0, 999)), 3),
                "global_y": round(2133000 + float(rng.uniform(0, 999)), 3),
                "length": 14.5, "width": 6.0, "v_class": 2.0,
                "vel": round(30 + float(rng.normal()), 3), "acc": round(float(rng.normal()), 3),
                "lane": int(rng.choice([5, 6, 6, 6])), "preceding": v - 1,
                "following": (v + 1) % (spec.vehicles + 1),
                "space_headway": 40.0 if v > 1 else 0.0,
                "time_headway": float(rng.choice([1.333, 9999.99]))})
    return rows


def time_text(t: int, how: str) -> str:
    if how == "seconds":
        return str(int(round(t, -3)))
    if how == "sig6":
        return f"{t:.5E}"
    return str(t)


def token(row: dict, c: str, spec: Spec) -> str:
    if c == "global_time":
        return time_text(row[c], spec.time)
    v = row[c]
    return str(int(v)) if c in ngsim.INT_COLUMNS else f"{v:.3f}"


def expected_row(row: dict, columns: list[str], spec: Spec) -> tuple:
    out = []
    for c in columns:
        v = float(time_text(row[c], spec.time)) if c == "global_time" else row[c]
        out.append(float(v))
    return tuple(out)


@dataclass
class Built:
    path: Path
    columns: list[str]  # what read_frames is asked for
    lines: list[tuple[bytes, tuple | None]]  # (line with its end, expected row or None)
    expected: set[tuple]
    damaged_line: int | None
    data: bytes  # the uncompressed text


def build(spec: Spec, folder: Path) -> Built:
    rng = np.random.default_rng(spec.seed)
    periods = [period_rows(rng, k, spec, tag=k) for k in range(spec.periods)]
    others = period_rows(rng, 0, spec, tag=9) if spec.fmt == "csv" and spec.other_location else []
    columns = [c for c in ngsim.COLUMNS if not (c == "global_time" and spec.time == "absent")]

    # row order
    ordered: list[list[dict]] = []
    for rows in periods:
        if spec.order == "vehicles":
            vs = rng.permutation(spec.vehicles) + 1
            rows = [r for v in vs for r in rows if r["vehicle"] == v]
        elif spec.order == "frames":
            rows = sorted(rows, key=lambda r: (r["frame"], r["vehicle"]))
        ordered.append(rows)
    kept = [r for rows in ordered for r in rows]
    if spec.order == "shuffle":
        kept = [kept[i] for i in rng.permutation(len(kept))]
    for _ in range(spec.duplicates):  # an exact copy right after its row
        i = int(rng.integers(len(kept)))
        kept.insert(i + 1, kept[i])
    rows_out: list[tuple[dict, str]] = [(r, "i-80") for r in kept]
    for r in others:  # another location's rows, anywhere
        rows_out.insert(int(rng.integers(len(rows_out) + 1)), (r, "us-101"))

    # fields
    fields = [ngsim.FIELD_OF[c] for c in columns]
    if spec.fmt == "csv":
        fields = [("v_length" if f == "v_Length" else f) for f in fields] + list(EXTRA) + ["Location"]
        if spec.shuffle_columns:
            fields = [fields[i] for i in rng.permutation(len(fields))]
    canon = {ngsim.FIELD_OF[c].lower(): c for c in columns}

    def cell(r: dict, loc: str, f: str) -> str:
        c = canon.get(f.lower())
        if c is None:
            return loc if f == "Location" else "NA"
        text = token(r, c, spec)
        if spec.quoting == "thousands" and f in BIG:
            return f'"{float(text):,.3f}"' if spec.time != "sig6" or f != "Global_Time" else text
        return text

    def join(values: list[str]) -> str:
        if spec.quoting == "all":
            values = [v if v.startswith('"') else f'"{v}"' for v in values]
        if spec.fmt == "csv" or spec.sep == "commas":
            return ",".join(values)
        if spec.sep == "aligned":
            return "   " + "  ".join(f"{v:>14}" for v in values) + "  "
        return ("\t" if spec.sep == "tabs" else " ").join(values)

    end = "\r\n" if spec.crlf else "\n"
    lines: list[tuple[str, tuple | None]] = []
    if spec.fmt == "csv":
        case = {"asis": str, "lower": str.lower, "upper": str.upper}[spec.case]
        lines.append((join([case(f) for f in fields]), None))
    for r, loc in rows_out:
        lines.append((join([cell(r, loc, f) for f in fields]),
                      expected_row(r, columns, spec) if loc == "i-80" else None))
    if spec.blank_lines:
        for _ in range(2):
            i = int(rng.integers(1 if spec.fmt == "csv" else 0, len(lines) + 1))
            lines.insert(i, ("  ", None))
    expected = {row for _, row in lines if row is not None}

    # damage (to the text, before compression)
    damaged: int | None = None
    data_lines = [i for i, (_, row) in enumerate(lines) if row is not None]
    if spec.damage in ("garble", "drop_field", "add_field"):
        damaged = data_lines[int(rng.integers(len(data_lines)))]
        text, row = lines[damaged]
        parts = text.split(",") if (spec.fmt == "csv" or spec.sep == "commas") else text.split()
        j = int(rng.integers(len(parts)))
        if spec.damage == "garble":
            parts[j] = spec.garble
        elif spec.damage == "drop_field":
            del parts[j]
        else:
            parts.insert(j, "1")
        lines[damaged] = (join([p.strip('"') for p in parts]) if spec.quoting == "all"
                          else join(parts), row)
    elif spec.damage == "header":
        if spec.fmt == "csv":
            names = lines[0][0].split(",")
            j = int(rng.integers(len(names)))
            if names[j].strip('"').lower() != "location":
                names[j] = spec.garble
            lines[0] = (",".join(names), None)
        else:  # a header line that is not NGSIM's
            lines.insert(0, (join(["id", "frame", "time", "x"]), None))
    elif spec.damage in ("differing", "misplaced"):
        src = lines[data_lines[int(rng.integers(len(data_lines)))]]
        text = src[0]
        if spec.damage == "differing":  # the same (vehicle, frame), another speed
            parts = text.split(",") if (spec.fmt == "csv" or spec.sep == "commas") else text.split()
            j = fields.index("v_Vel")
            parts[j] = parts[j].replace(parts[j].strip('"'), "77.777")
            text = ",".join(parts) if (spec.fmt == "csv" or spec.sep == "commas") else " ".join(parts)
        damaged = int(rng.integers(1 if spec.fmt == "csv" else 0, len(lines) + 1))
        lines.insert(damaged, (text, None))

    bom = b"\xef\xbb\xbf" if spec.bom else b""
    encoded = [(t + end).encode() for t, _ in lines]
    encoded[0] = bom + encoded[0]
    data = b"".join(encoded)
    name = "trajectories" + (".csv" if spec.fmt == "csv" else ".txt")
    packed = data
    if spec.compression in ("gzip", "gzip-nosuffix"):
        packed = gzip.compress(data, mtime=0)
        name += ".gz" if spec.compression == "gzip" else ""
    elif spec.compression == "bz2":
        packed = bz2.compress(data)
    elif spec.compression == "xz":
        packed = lzma.compress(data)
    cut: int | None = None
    if spec.damage == "truncate":
        cut = int(rng.integers(1, len(packed)))
        packed = packed[:cut]
    path = folder / name
    path.write_bytes(packed)
    with_lines = [(e, row) for e, (_, row) in zip(encoded, lines, strict=True)]
    if cut is not None and spec.compression == "none":
        # only the lines wholly before the cut are expected
        prefix, n = [], 0
        for e, row in with_lines:
            n += len(e)
            if n <= cut:
                prefix.append(row)
        expected = {row for row in prefix if row is not None}
    return Built(path, columns, with_lines, expected, damaged, data)


# ----------------------------------------------------------------------------------------
# the property
# ----------------------------------------------------------------------------------------
def must_read(spec: Spec) -> bool:
    """Undamaged, and periods the reader can tell apart (by exact-enough times, or by
    file order); 15 minutes apart, a 6-digit Global_Time no longer tells them."""
    if spec.damage != "none":
        return False
    if spec.periods == 1 or spec.time in ("exact", "seconds"):
        return True
    return spec.order != "shuffle"


def canonical(got, stats: ngsim.ReadStats, columns: list[str]) -> tuple[Counter, dict]:
    """(rows as tuples with ids less their source's offset, source of each tag's rows)."""
    stride = stats.id_stride or 10**18
    arr = {c: got[c].to_numpy() for c in columns}
    source = arr["vehicle"] // stride
    for c in ("preceding", "following"):
        nonzero = arr[c] != 0
        assert np.all(arr[c][nonzero] // stride == source[nonzero]), c  # same source as its row
        arr[c] = np.where(nonzero, arr[c] % stride, 0)
    arr["vehicle"] = arr["vehicle"] % stride
    rows = Counter(zip(*[arr[c].astype(float) for c in columns], strict=True))
    tags: dict[int, Counter] = {}
    for tag, s in zip(np.floor(arr["local_x"] - 60).astype(int), source, strict=True):
        tags.setdefault(int(tag), Counter())[int(s)] += 1
    return rows, tags


def check(spec: Spec, built: Built) -> str:
    try:
        got, stats = ngsim.read_frames([built.path], columns=built.columns, chunksize=3)
    except InputError as exc:
        msg = str(exc)
        assert "\n" not in msg and str(built.path) in msg, msg
        assert not must_read(spec), f"refused a readable variant: {msg}"
        return "refused"
    rows, tags = canonical(got, stats, built.columns)
    twice = sum(n > 1 for n in rows.values())  # a damaged row may stand in another period
    assert twice <= (0 if must_read(spec) else 1) and max(rows.values()) <= 2, rows
    missing = built.expected - set(rows)
    extra = set(rows) - built.expected
    if must_read(spec):
        assert not missing and not extra, (len(missing), len(extra))
        assert stats.dropped["exact_duplicates"] == spec.duplicates
        n_other = sum(row is None for _, row in built.lines) - (spec.fmt == "csv") - \
            2 * spec.blank_lines
        assert stats.dropped["other_location"] == n_other
    elif spec.damage == "truncate" and spec.compression != "none":
        assert len(extra) <= 1, len(extra)  # a cut stream is refused or read up to the cut
    else:
        assert len(missing) <= 2 and len(extra) <= 1, (len(missing), len(extra))
    # every period in one source of its own (no period split in two, none merged)
    main_source = {}
    for tag, per in tags.items():
        s, n = per.most_common(1)[0]
        assert sum(per.values()) - n <= (0 if must_read(spec) else 2), (tag, per)
        main_source[tag] = s
    if must_read(spec):
        assert len(set(main_source.values())) == len(main_source) == spec.periods
    return "read"


def check_cli(spec: Spec, built: Built, folder: Path) -> None:
    """``mergeirl extract`` on the variant: exit 0, or 2 with one line and no traceback; a
    read refused with the extract's columns is the same line."""
    try:
        ngsim.read_frames([built.path], columns=READ_COLUMNS)
        refused = None
    except InputError as exc:
        refused = " ".join(str(exc).split())
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["extract", str(built.path), "--run", str(folder / "run"), "--samples", "3",
                     "--no-progress"])
    text = err.getvalue()
    assert code in (0, 2), code
    assert "Traceback" not in text
    if code == 2:
        assert text.count("\n") == 1 and text.startswith("mergeirl extract: error: "), text
    if refused is not None:
        assert code == 2 and text == f"mergeirl extract: error: {refused}\n", text


# Reproducible (derandomize, no database); no shrinking: a failing variant is printed as
# generated, as shrinking these specs takes minutes.
@settings(max_examples=220, deadline=None, derandomize=True, database=None,
          phases=[Phase.explicit, Phase.generate],
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(spec=specs())
def test_reader_reads_exactly_or_refuses_in_one_line(spec: Spec) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        built = build(spec, Path(tmp))
        outcome = check(spec, built)
        OUTCOMES[f"{spec.fmt}-{outcome}"] += 1
        OUTCOMES["examples"] += 1
        if spec.cli:
            check_cli(spec, built, Path(tmp))
            OUTCOMES["cli"] += 1


def test_fuzzing_covered_both_formats_and_outcomes() -> None:
    if not OUTCOMES:
        pytest.skip("runs after the fuzz test")
    assert OUTCOMES["examples"] >= 200
    for key in ("native-read", "native-refused", "csv-read", "csv-refused"):
        assert OUTCOMES[key] >= 20, OUTCOMES
    assert OUTCOMES["cli"] >= 30, OUTCOMES
