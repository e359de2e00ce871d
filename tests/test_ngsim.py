"""The NGSIM reader: both formats, separators, gzip, chunking, ids, duplicates, bad input."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mergeirl import ngsim
from mergeirl.cli import main
from mergeirl.errors import InputError

CSV_HEADER = ["Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
              "Global_X", "Global_Y", "v_length", "v_Width", "v_Class", "v_Vel", "v_Acc",
              "Lane_ID", "O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement",
              "Preceding", "Following", "Space_Headway", "Time_Headway", "Location"]
CSV_EXTRA = {"O_Zone": "NA", "D_Zone": "NA", "Int_ID": "NA", "Section_ID": "NA",
             "Direction": "NA", "Movement": "NA"}


def frames_table(n_vehicles: int = 3, n_frames: int = 5, seed: int = 0, t0: int = 1113433136100
                 ) -> pd.DataFrame:
    """A small, valid frames table: vehicles 1..n in lane 6, each following the one before."""
    rng = np.random.default_rng(seed)
    rows = []
    for v in range(1, n_vehicles + 1):
        for f in range(10, 10 + n_frames):
            rows.append({
                "vehicle": v, "frame": f, "total_frames": n_frames, "global_time": t0 + 100 * f,
                "local_x": 66.0 + rng.random(), "local_y": 500.0 - 40 * v + 3 * (f - 10),
                "global_x": 6042000.0 + rng.random(), "global_y": 2133000.0 + rng.random(),
                "length": 14.5, "width": 6.0, "v_class": 2.0,
                "vel": round(30 + rng.normal(), 3), "acc": round(rng.normal(), 3), "lane": 6,
                "preceding": v - 1, "following": (v + 1) % (n_vehicles + 1),
                "space_headway": 40.0 if v > 1 else 0.0, "time_headway": 1.333})
    df = pd.DataFrame(rows)
    for c in ngsim.COLUMNS:
        df[c] = df[c].astype(np.int64 if c in ngsim.INT_COLUMNS else np.float64)
    return df[list(ngsim.COLUMNS)].round(3)


def native_lines(df: pd.DataFrame) -> list[str]:
    return [" ".join(str(int(r[c])) if c in ngsim.INT_COLUMNS else f"{r[c]:.3f}"
                     for c in ngsim.COLUMNS) for _, r in df.iterrows()]


def write_text(path: Path, lines: list[str], sep: str = "\n") -> Path:
    data = (sep.join(lines) + sep).encode()
    path.write_bytes(gzip.compress(data) if path.suffix == ".gz" else data)
    return path


def csv_lines(df: pd.DataFrame, location: str = "i-80", header: list[str] = CSV_HEADER
              ) -> list[str]:
    field = {f.lower(): c for c, f in ngsim.FIELD_OF.items()}
    out = []
    for _, r in df.iterrows():
        vals = []
        for h in header:
            c = field.get(h.lower())
            if h == "Location":
                vals.append(location)
            elif c is None:
                vals.append(CSV_EXTRA.get(h, "x"))
            else:
                vals.append(str(int(r[c])) if c in ngsim.INT_COLUMNS else f"{r[c]:.3f}")
        out.append(",".join(vals))
    return out


def assert_same(got: pd.DataFrame, want: pd.DataFrame) -> None:
    pd.testing.assert_frame_equal(got.reset_index(drop=True), want.reset_index(drop=True),
                                  check_exact=False, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------------------
# good input
# ----------------------------------------------------------------------------------------
def test_native_round_trip_columns_and_dtypes(tmp_path: Path) -> None:
    df = frames_table()
    path = ngsim.write_native(tmp_path / "t.txt", df)
    got, stats = ngsim.read_frames([path])
    assert tuple(got.columns) == ngsim.COLUMNS
    for c in ngsim.COLUMNS:
        assert got[c].dtype == (np.int64 if c in ngsim.INT_COLUMNS else np.float64), c
    assert_same(got, df)
    assert stats.rows_read == len(df) and stats.duplicates_dropped == 0
    assert stats.formats == ("native",) and stats.files == (str(path),)


@pytest.mark.parametrize("style", ["aligned", "tabs", "single", "crlf", "blank-lines", "bom"])
def test_native_separators(tmp_path: Path, style: str) -> None:
    df = frames_table()
    lines = native_lines(df)
    sep = "\n"
    if style == "aligned":  # runs of spaces, leading and trailing blanks, as in I-80 files
        lines = ["   " + "  ".join(f"{t:>12}" for t in ln.split()) + "   " for ln in lines]
    elif style == "tabs":
        lines = ["\t".join(ln.split()) for ln in lines]
    elif style == "crlf":
        sep = "\r\n"
    elif style == "bom":
        lines[0] = "\ufeff" + lines[0]
    elif style == "blank-lines":
        lines = ["", *lines[:4], "   ", *lines[4:], ""]
    path = write_text(tmp_path / "t.txt", lines, sep)
    got, _ = ngsim.read_frames([path])
    assert_same(got, df)


def test_gzip_native_and_csv(tmp_path: Path) -> None:
    df = frames_table()
    got, _ = ngsim.read_frames([write_text(tmp_path / "t.txt.gz", native_lines(df))])
    assert_same(got, df)
    path = write_text(tmp_path / "c.csv.gz", [",".join(CSV_HEADER), *csv_lines(df)])
    got, stats = ngsim.read_frames([path])
    assert stats.formats == ("csv",)
    assert_same(got, df)


def test_small_chunks_give_the_same_table(tmp_path: Path) -> None:
    df = frames_table(n_vehicles=7, n_frames=9)
    path = write_text(tmp_path / "t.txt", native_lines(df))
    whole, _ = ngsim.read_frames([path], chunksize=1_000_000)
    for chunk in (1, 2, 5):
        got, stats = ngsim.read_frames([path], chunksize=chunk)
        assert stats.rows_read == len(df)
        assert_same(got, whole)


def test_columns_subset(tmp_path: Path) -> None:
    df = frames_table()
    path = ngsim.write_native(tmp_path / "t.txt", df)
    got, _ = ngsim.read_frames([path], columns=["local_y", "lane"])
    assert list(got.columns) == ["vehicle", "frame", "local_y", "lane"]
    assert_same(got, df[["vehicle", "frame", "local_y", "lane"]])
    with pytest.raises(ValueError, match="unknown columns"):
        ngsim.read_frames([path], columns=["speed"])


def test_duplicates_dropped_and_counted(tmp_path: Path) -> None:
    df = frames_table()
    changed = df.iloc[[3]].assign(vel=99.0)  # same (vehicle, frame), other values
    dup = pd.concat([df, df.iloc[[0, 5]], changed], ignore_index=True)
    path = ngsim.write_native(tmp_path / "t.txt", dup)
    got, stats = ngsim.read_frames([path])
    assert stats.rows_read == len(df) + 3
    assert stats.duplicates_dropped == 3 and stats.duplicates_differing == 1
    assert stats.rows == len(df)
    assert_same(got, df)  # the first row of each pair is kept
    assert not got.duplicated(["vehicle", "frame"]).any()


def test_csv_filtered_by_location_header_case_and_extra_columns(tmp_path: Path) -> None:
    i80 = frames_table(n_vehicles=3, seed=1)
    us101 = frames_table(n_vehicles=2, seed=2)
    lines = [",".join(CSV_HEADER), *csv_lines(us101, "us-101")[:4], *csv_lines(i80, "I-80"),
             *csv_lines(us101, "us-101")[4:]]
    path = write_text(tmp_path / "all.csv", lines)
    got, stats = ngsim.read_frames([path])  # default location i-80, matched case-insensitively
    assert_same(got, i80)
    assert stats.rows_scanned == len(i80) + len(us101) and stats.rows_read == len(i80)
    got, _ = ngsim.read_frames([path], location="us-101")
    assert_same(got, us101)


def test_csv_missing_float_is_nan(tmp_path: Path) -> None:
    df = frames_table()
    lines = csv_lines(df)
    idx = CSV_HEADER.index("Space_Headway")
    fields = lines[2].split(",")
    fields[idx] = "NA"
    lines[2] = ",".join(fields)
    got, _ = ngsim.read_frames([write_text(tmp_path / "c.csv", [",".join(CSV_HEADER), *lines])])
    assert np.isnan(got["space_headway"].iloc[2])
    assert np.isfinite(got["space_headway"].drop(index=2)).all()


def test_several_native_files_get_unique_vehicle_ids(tmp_path: Path) -> None:
    a, b = frames_table(seed=1), frames_table(seed=2)  # the same ids 1..3 in both
    pa_ = ngsim.write_native(tmp_path / "a.txt", a)
    pb = ngsim.write_native(tmp_path / "b.txt", b)
    got, stats = ngsim.read_frames([pa_, pb])
    assert stats.rows_read == len(a) + len(b) and stats.duplicates_dropped == 0
    assert stats.id_stride == ngsim.ID_STRIDE
    first, second = got.iloc[:len(a)], got.iloc[len(a):]
    assert_same(first, a)  # the first file keeps its ids
    off = ngsim.ID_STRIDE
    np.testing.assert_array_equal(second["vehicle"], b["vehicle"] + off)
    np.testing.assert_array_equal(second["preceding"],
                                  np.where(b["preceding"] != 0, b["preceding"] + off, 0))
    np.testing.assert_array_equal(second["following"],
                                  np.where(b["following"] != 0, b["following"] + off, 0))


def test_csv_periods_reusing_ids_are_told_apart(tmp_path: Path) -> None:
    # The combined csv holds I-80's periods in one file; each numbers vehicles and frames anew.
    p1 = frames_table(seed=1, t0=1113433136100)
    p2 = frames_table(seed=2, t0=1113433136100 + 3_600_000)  # one hour later
    path = write_text(tmp_path / "c.csv", [",".join(CSV_HEADER), *csv_lines(p1), *csv_lines(p2)])
    got, stats = ngsim.read_frames([path])
    assert stats.periods == (2,) and stats.duplicates_dropped == 0
    assert len(got) == len(p1) + len(p2)
    assert got["vehicle"].nunique() == p1["vehicle"].nunique() + p2["vehicle"].nunique()
    second = got.iloc[len(p1):]
    np.testing.assert_array_equal(second["vehicle"], p2["vehicle"] + ngsim.ID_STRIDE)


def test_whitespace_separated_file_with_header(tmp_path: Path) -> None:
    df = frames_table()
    header = [ngsim.FIELD_OF[c] for c in ngsim.COLUMNS]
    path = write_text(tmp_path / "t.txt", ["  ".join(header), *native_lines(df)])
    got, stats = ngsim.read_frames([path])
    assert stats.formats == ("csv",)
    assert_same(got, df)


def test_header_detection_needs_vehicle_id(tmp_path: Path) -> None:
    df = frames_table()
    path = write_text(tmp_path / "t.csv", [",".join(CSV_HEADER), *csv_lines(df)])
    assert ngsim.read_frames([path])[1].formats == ("csv",)
    path = ngsim.write_native(tmp_path / "t.txt", df)
    assert ngsim.read_frames([path])[1].formats == ("native",)


# ----------------------------------------------------------------------------------------
# bad input: one line, exit 2, file + line/column named
# ----------------------------------------------------------------------------------------
def run_cli(capsys: pytest.CaptureFixture[str], tmp_path: Path, *paths: Path) -> str:
    code = main(["extract", *map(str, paths), "--run", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()  # nothing written
    return err


def test_bad_wrong_column_count(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = native_lines(frames_table())
    lines[3] += " 7.5"
    path = write_text(tmp_path / "t.txt", lines)
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "line 4" in err and "expected 18 columns, found 19" in err
    lines = native_lines(frames_table())
    lines[6] = " ".join(lines[6].split()[:-2])
    path = write_text(tmp_path / "u.txt", lines)
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "line 7" in err and "found 16" in err


def test_bad_column_count_in_later_chunk_names_the_line(tmp_path: Path) -> None:
    lines = native_lines(frames_table(n_vehicles=5))
    lines.insert(11, "")
    lines[17] += " 1"
    path = write_text(tmp_path / "t.txt", lines)
    with pytest.raises(InputError, match=r"t\.txt: line 18: expected 18 columns, found 19"):
        ngsim.read_frames([path], chunksize=3)


def test_bad_first_line_column_count(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = [ln + " 0" for ln in native_lines(frames_table())]  # every line has 19 fields
    path = write_text(tmp_path / "t.txt", lines)
    err = run_cli(capsys, tmp_path, path)
    assert "line 1" in err and "found 19" in err


def test_bad_non_numeric_value(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = native_lines(frames_table())
    fields = lines[4].split()
    fields[11] = "fast"  # v_Vel
    lines[4] = " ".join(fields)
    path = write_text(tmp_path / "t.txt", lines)
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "line 5" in err and "v_Vel" in err and "'fast'" in err
    assert "not a number" in err


def test_bad_non_numeric_in_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = csv_lines(frames_table())
    fields = lines[2].split(",")
    fields[CSV_HEADER.index("Local_Y")] = "12;5"
    lines[2] = ",".join(fields)
    path = write_text(tmp_path / "c.csv", [",".join(CSV_HEADER), *lines])
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "line 4" in err and "Local_Y" in err and "not a number" in err


def test_bad_fraction_in_id_column(tmp_path: Path) -> None:
    lines = native_lines(frames_table())
    fields = lines[1].split()
    fields[0] = "2.5"
    lines[1] = " ".join(fields)
    path = write_text(tmp_path / "t.txt", lines)
    with pytest.raises(InputError, match=r"line 2, column Vehicle_ID .*'2\.5' is not a whole"):
        ngsim.read_frames([path])


def test_bad_csv_missing_header_fields(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    header = [h for h in CSV_HEADER if h not in ("Space_Headway", "v_Vel")]
    path = write_text(tmp_path / "c.csv", [",".join(header), *csv_lines(frames_table(),
                                                                          header=header)])
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "line 1" in err and "header lacks fields" in err
    assert "Space_Headway" in err and "v_Vel" in err


def test_bad_csv_row_field_count(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = csv_lines(frames_table())
    lines[5] = lines[5] + ",extra"
    path = write_text(tmp_path / "c.csv", [",".join(CSV_HEADER), *lines])
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "line 7" in err and "expected 25 fields" in err


@pytest.mark.parametrize("content", [b"", b"\n\n   \n", "gz"])
def test_bad_empty_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], content) -> None:
    path = tmp_path / ("e.txt.gz" if content == "gz" else "e.txt")
    path.write_bytes(gzip.compress(b"") if content == "gz" else content)
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "empty file" in err


def test_bad_csv_header_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_text(tmp_path / "c.csv", [",".join(CSV_HEADER)])
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "empty file" in err


def test_bad_no_rows_for_location(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_text(tmp_path / "c.csv", [",".join(CSV_HEADER),
                                           *csv_lines(frames_table(), "us-101")])
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "no rows for location 'i-80'" in err and "us-101" in err


def test_bad_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = ngsim.write_native(tmp_path / "t.txt", frames_table())
    err = run_cli(capsys, tmp_path, good, tmp_path / "nope.txt")
    assert str(tmp_path / "nope.txt") in err and "file not found" in err


def test_bad_second_file_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = ngsim.write_native(tmp_path / "a.txt", frames_table())
    lines = native_lines(frames_table())
    lines[2] = lines[2].replace(" ", " x ", 1)
    bad = write_text(tmp_path / "b.txt", lines)
    err = run_cli(capsys, tmp_path, good, bad)
    assert str(bad) in err and str(good) not in err and "line 3" in err


def test_bad_gzip(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "t.txt.gz"
    path.write_bytes(b"this is not gzip data\n")
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err


# ----------------------------------------------------------------------------------------
# the formats people have
# ----------------------------------------------------------------------------------------
def with_thousands(line: str, fields: list[int]) -> str:
    """A csv line with the given fields written as the NGSIM portal's export does:
    quoted, with thousands separators ("6,042,061.690")."""
    values = line.split(",")
    for i in fields:
        values[i] = f'"{float(values[i]):,.3f}"'
    return ",".join(values)


def test_thousands_separators_in_quoted_fields(tmp_path: Path) -> None:
    df = frames_table()
    big = [CSV_HEADER.index(h) for h in ("Global_Time", "Global_X", "Global_Y", "Local_Y")]
    lines = [with_thousands(ln, big) for ln in csv_lines(df)]
    assert '"6,042,' in lines[0]
    got, _ = ngsim.read_frames([write_text(tmp_path / "c.csv", [",".join(CSV_HEADER), *lines])])
    assert_same(got, df)
    # and in a headerless comma-separated native file
    native = [with_thousands(",".join(ln.split()), [3, 6, 7]) for ln in native_lines(df)]
    got, stats = ngsim.read_frames([write_text(tmp_path / "n.txt", native)])
    assert stats.formats == ("native",)
    assert_same(got, df)


def test_misplaced_thousands_separator_is_not_a_number(tmp_path: Path) -> None:
    lines = csv_lines(frames_table())
    values = lines[1].split(",")
    values[CSV_HEADER.index("Global_X")] = '"60,42,061.690"'
    lines[1] = ",".join(values)
    with pytest.raises(InputError, match=r"line 3, column Global_X .*'60,42,061.690' is not a number"):
        ngsim.read_frames([write_text(tmp_path / "c.csv", [",".join(CSV_HEADER), *lines])])


def test_headerless_comma_separated_native(tmp_path: Path) -> None:
    df = frames_table()
    path = write_text(tmp_path / "t.csv", [",".join(ln.split()) for ln in native_lines(df)])
    got, stats = ngsim.read_frames([path])
    assert stats.formats == ("native",)
    assert_same(got, df)
    lines = [",".join(ln.split()) for ln in native_lines(df)]
    lines[4] += ",0"
    with pytest.raises(InputError, match=r"line 5: expected 18 comma-separated columns, found 19"):
        ngsim.read_frames([write_text(tmp_path / "u.csv", lines)])


def test_csv_bom_crlf_quoted_lower_case(tmp_path: Path) -> None:
    df = frames_table()
    header = ",".join(f'"{h.lower()}"' for h in CSV_HEADER)
    lines = [",".join(f'"{v}"' for v in ln.split(",")) for ln in csv_lines(df)]
    path = tmp_path / "c.csv"
    path.write_bytes(b"\xef\xbb\xbf" + ("\r\n".join([header, *lines]) + "\r\n").encode())
    got, stats = ngsim.read_frames([path])
    assert stats.formats == ("csv",) and stats.location == "i-80"
    assert_same(got, df)


@pytest.mark.parametrize("codec", ["gzip", "bz2", "xz"])
def test_compression_told_by_content_not_name(tmp_path: Path, codec: str) -> None:
    import bz2
    import lzma

    df = frames_table()
    data = ("\n".join(native_lines(df)) + "\n").encode()
    packed = {"gzip": gzip.compress, "bz2": bz2.compress, "xz": lzma.compress}[codec](data)
    path = tmp_path / "trajectories.txt"  # no .gz / .bz2 / .xz suffix
    path.write_bytes(packed)
    got, _ = ngsim.read_frames([path])
    assert_same(got, df)


def test_truncated_gzip_is_refused(tmp_path: Path) -> None:
    data = gzip.compress(("\n".join(native_lines(frames_table(n_vehicles=20))) + "\n").encode())
    path = tmp_path / "t.txt.gz"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"t\.txt\.gz: cannot read \(.*end-of-stream"):
        ngsim.read_frames([path])


@pytest.mark.parametrize("case, found", [
    ("semicolon", r"line 1: fields separated by semicolons \(';', 25 fields\)"),
    ("semicolon-native", r"line 1: fields separated by semicolons \(';', 18 fields\)"),
    ("utf16", r"encoded as UTF-16 \(byte-order mark FFFE\)"),
    ("utf16-no-bom", r"line 1: holds NUL bytes: UTF-16 text without a byte-order mark"),
    ("zip", r"a zip archive \(or an \.xlsx workbook\), not text"),
    ("latin1", r"line 1: not UTF-8 text \(byte 0xE9 at position 2\)"),
    ("other-header", r"line 1: a header line without a Vehicle_ID column \(found 'id', 'frame'"),
])
def test_refusals_say_what_was_found(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                     case: str, found: str) -> None:
    import zipfile

    df = frames_table()
    text = "\n".join([",".join(CSV_HEADER), *csv_lines(df)]) + "\n"
    path = tmp_path / "in.csv"
    if case == "semicolon":
        path.write_text(text.replace(",", ";"))
    elif case == "semicolon-native":  # a European spreadsheet's export: decimal commas
        path.write_text("\n".join(";".join(ln.split()).replace(".", ",")
                                  for ln in native_lines(df)) + "\n")
    elif case == "utf16":
        path.write_bytes(text.encode("utf-16"))
    elif case == "utf16-no-bom":
        path.write_bytes(text.encode("utf-16-le"))
    elif case == "zip":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("trajectories.csv", text)
    elif case == "latin1":
        path.write_bytes("Vé,Vehicle_ID\n1,2\n".encode("latin-1"))
    else:
        path.write_text("id,frame,time\n1,2,3\n")
    with pytest.raises(InputError, match=found):
        ngsim.read_frames([path])
    err = run_cli(capsys, tmp_path, path)
    assert str(path) in err and "expected 18 columns, found 1" not in err


# ----------------------------------------------------------------------------------------
# nothing lost without a word: periods, duplicates, the same input twice
# ----------------------------------------------------------------------------------------
def three_periods(hours: float = 1.0) -> list[pd.DataFrame]:
    """Three recording periods reusing vehicle ids 1..3 and frames 10..14."""
    return [frames_table(seed=k, t0=1113433136100 + int(k * hours * 3_600_000)) for k in range(3)]


def assert_periods(got: pd.DataFrame, stats: ngsim.ReadStats, periods: list[pd.DataFrame]
                   ) -> None:
    """Each source of ``got`` is one of ``periods`` (ids less the source's offset)."""
    stride = stats.id_stride
    assert stride and len(got) == sum(len(p) for p in periods)
    source = got["vehicle"].to_numpy() // stride
    for k, part in got.groupby(source):
        part = part.sort_values(["vehicle", "frame"]).reset_index(drop=True)
        for c in ("vehicle", "preceding", "following"):
            part[c] = np.where(part[c] != 0, part[c] - k * stride, 0)
        assert any(len(p) == len(part) and np.allclose(
            p.drop(columns="global_time").to_numpy(float),
            part.drop(columns="global_time").to_numpy(float)) for p in periods), k


def test_rounded_times_periods_told_apart_by_file_order(tmp_path: Path) -> None:
    periods = three_periods()
    allp = pd.concat(periods, ignore_index=True)
    allp["global_time"] = [float(f"{t:.5E}") for t in allp["global_time"]]  # a spreadsheet's
    path = write_text(tmp_path / "c.csv", [",".join(CSV_HEADER), *csv_lines(allp)])
    got, stats = ngsim.read_frames([path])
    assert stats.periods == (3,) and stats.periods_by == ("file_order",)
    assert stats.duplicates_dropped == 0
    assert_periods(got, stats, periods)


def test_absent_time_periods_told_apart_by_file_order(tmp_path: Path) -> None:
    periods = three_periods()
    header = [h for h in CSV_HEADER if h != "Global_Time"]
    lines = csv_lines(pd.concat(periods, ignore_index=True), header=header)
    path = write_text(tmp_path / "c.csv", [",".join(header), *lines])
    cols = [c for c in ngsim.COLUMNS if c != "global_time"]
    got, stats = ngsim.read_frames([path], columns=cols)
    assert stats.periods == (3,) and stats.periods_by == ("file_order",)
    assert_periods(got.assign(global_time=0.0), stats,
                   [p.assign(global_time=0.0) for p in periods])


@pytest.mark.parametrize("time", ["rounded", "absent"])
def test_periods_nothing_tells_apart_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                 time: str) -> None:
    allp = pd.concat(three_periods(), ignore_index=True).sample(frac=1.0, random_state=3)
    allp["global_time"] = [float(f"{t:.5E}") for t in allp["global_time"]]
    header = CSV_HEADER if time == "rounded" else [h for h in CSV_HEADER if h != "Global_Time"]
    path = write_text(tmp_path / "c.csv", [",".join(header), *csv_lines(allp, header=header)])
    lost = r"15 of 45 rows \(33\.3%\)" if time == "rounded" else r"30 of 45 rows \(66\.7%\)"
    with pytest.raises(InputError, match=rf"c\.csv: {lost} repeat a \(vehicle, "
                                          r"frame\) pair with other values; likely cause: several "
                                          r"recording periods"):
        ngsim.read_frames([path], columns=["local_y", "vel", "lane"])
    err = run_cli(capsys, tmp_path, path)
    assert ("Global_Time rounded" if time == "rounded" else "no Global_Time column") in err


def test_glitched_times_make_no_period(tmp_path: Path) -> None:
    one = frames_table(n_vehicles=4, n_frames=8)
    one.loc[[3, 17], "global_time"] += 5e8  # two rows ~6 days off
    got, stats = ngsim.read_frames([write_text(tmp_path / "a.csv", [",".join(CSV_HEADER),
                                                                    *csv_lines(one)])])
    assert stats.periods == (1,) and stats.id_stride == 0
    assert_same(got, one)
    periods = three_periods()
    allp = pd.concat(periods, ignore_index=True)
    allp.loc[7, "global_time"] -= 7e8
    got, stats = ngsim.read_frames([write_text(tmp_path / "b.csv", [",".join(CSV_HEADER),
                                                                    *csv_lines(allp)])])
    assert stats.periods == (3,) and stats.periods_by == ("global_time",)
    assert stats.duplicates_dropped == 0
    assert_periods(got, stats, periods)  # the glitched row joined its vehicle's period


def test_native_files_joined_into_one_are_told_apart(tmp_path: Path) -> None:
    periods = three_periods()
    path = write_text(tmp_path / "all.txt", native_lines(pd.concat(periods, ignore_index=True)))
    got, stats = ngsim.read_frames([path])
    assert stats.periods == (3,) and stats.periods_by == ("global_time",)
    assert_periods(got, stats, periods)


def test_same_input_twice_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = ngsim.write_native(tmp_path / "a.txt", frames_table())
    b = ngsim.write_native(tmp_path / "b.txt.gz", frames_table())  # the same rows, compressed
    with pytest.raises(InputError, match=r"a\.txt: the same 15 rows as .*a\.txt; the same input "
                                         r"given twice"):
        ngsim.read_frames([a, a])
    err = run_cli(capsys, tmp_path, a, b)
    assert f"{b}: the same 15 rows as {a}" in err


def test_differing_duplicates_above_the_share_are_refused(tmp_path: Path) -> None:
    df = frames_table(n_vehicles=4, n_frames=10)
    changed = df.iloc[:12].assign(vel=99.0)  # 12 > DIFFERING_MIN rows repeat with other values
    path = ngsim.write_native(tmp_path / "t.txt", pd.concat([df, changed], ignore_index=True))
    with pytest.raises(InputError, match=r"t\.txt: 12 of 52 rows \(23\.1%\) repeat a .*cause: "
                                         r"rows of other recordings .*Global_Time puts them in one"):
        ngsim.read_frames([path])
    few = ngsim.write_native(tmp_path / "u.txt", pd.concat([df, changed.iloc[:10]]))
    got, stats = ngsim.read_frames([few])
    assert stats.dropped["differing_duplicates"] == 10
    assert_same(got, df)


def test_every_dropped_row_is_counted(tmp_path: Path) -> None:
    i80, us101 = frames_table(seed=1), frames_table(n_vehicles=2, seed=2)
    dup = pd.concat([i80, i80.iloc[[0, 4]], i80.iloc[[6]].assign(acc=-3.0)], ignore_index=True)
    lines = [",".join(CSV_HEADER), *csv_lines(dup), *csv_lines(us101, "us-101")]
    got, stats = ngsim.read_frames([write_text(tmp_path / "c.csv", lines)])
    assert stats.dropped == {"exact_duplicates": 2, "differing_duplicates": 1,
                             "other_location": len(us101)}
    assert stats.rows_scanned - sum(stats.dropped.values()) == len(got) == len(i80)
    assert stats.to_dict()["dropped"] == stats.dropped


def test_own_leader_is_no_leader(tmp_path: Path) -> None:
    df = frames_table()
    df.loc[df["vehicle"] == 2, "preceding"] = 2  # vehicle 2 names itself
    got, stats = ngsim.read_frames([ngsim.write_native(tmp_path / "t.txt", df)])
    assert stats.own_leader == 5
    assert (got.loc[got["vehicle"] == 2, "preceding"] == 0).all()
    assert_same(got.drop(columns="preceding"), df.drop(columns="preceding"))


def test_ids_out_of_range_are_refused(tmp_path: Path) -> None:
    lines = native_lines(frames_table())
    fields = lines[2].split()
    fields[14] = "123456789012"  # Preceding
    lines[2] = " ".join(fields)
    with pytest.raises(InputError, match=r"column Preceding: 123456789012 \(in row 3 of those "
                                         r"read\) is not an id"):
        ngsim.read_frames([write_text(tmp_path / "t.txt", lines)])


def test_extract_records_and_prints_what_was_dropped(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    import json

    df = frames_table(n_vehicles=4, n_frames=8)
    df.loc[df["vehicle"] == 3, "preceding"] = 3
    path = ngsim.write_native(tmp_path / "t.txt", pd.concat([df, df.iloc[[1]]]))
    code = main(["extract", str(path), "--run", str(tmp_path / "run"), "--samples", "5",
                 "--no-progress", "--location", "us-101"])
    out = capsys.readouterr().out
    assert code == 0
    s = json.loads((tmp_path / "run" / "extract.json").read_text())
    assert s["rows_dropped"] == {"exact_duplicates": 1, "differing_duplicates": 0,
                                 "other_location": 0}
    assert s["own_leader_rows"] == 8 and s["dropped"]["no_leader"] == 8 + 8  # vehicle 1 leads
    assert s["config"]["location"] is None  # --location did not apply to a native file
    assert s["periods_by"] == ["none"]  # one period: nothing needed telling apart
    assert "rows dropped: exact duplicates" in out and "not applied" in out
    line = next(ln for ln in out.splitlines() if "naming themselves" in ln)
    assert line.split()[-1] == "8"


def test_missing_times_and_a_plain_file_named_gz(tmp_path: Path) -> None:
    df = frames_table()
    lines = csv_lines(df)
    idx = CSV_HEADER.index("Global_Time")
    lines = [",".join("NA" if i == idx else v for i, v in enumerate(ln.split(","))) for ln in lines]
    got, stats = ngsim.read_frames([write_text(tmp_path / "c.csv", [",".join(CSV_HEADER), *lines])])
    assert stats.periods == (1,) and np.isnan(got["global_time"]).all()
    assert_same(got.drop(columns="global_time"), df.drop(columns="global_time"))
    path = tmp_path / "t.txt.gz"  # not gzip data after all: read as the text it is
    path.write_text("\n".join(native_lines(df)) + "\n")
    assert_same(ngsim.read_frames([path])[0], df)
