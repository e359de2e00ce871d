"""Rows per second of reading and extracting the full-size simulated NGSIM file.

Simulates the default-size traffic (``mergeirl.simulate``) into a folder, then times
``ngsim.read_frames`` (all 18 columns) and ``extract.extract_run`` (read, features, labels,
transition model, writing the run folder) on its native text file.  With ``--csv`` it also
writes the same rows as a combined csv (header, Location and the extra NA columns, plus
as many rows of another location) and times reading that.  Prints one JSON object.

    python benchmarks/bench_read_extract.py [--dir DIR] [--vehicles N] [--csv]

``--dir`` keeps the simulated file between runs (it is simulated only if missing).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _simulate(folder: Path, n_vehicles: int | None, seed: int) -> tuple[Path, float]:
    from mergeirl import simulate

    path = folder / simulate.TRAJECTORIES_FILE
    if path.exists():
        return path, 0.0
    t = time.perf_counter()
    kw = {} if n_vehicles is None else {"n_vehicles": n_vehicles}
    simulate.simulate_to_dir(folder, seed=seed, **kw)
    return path, time.perf_counter() - t


def _write_csv(native: Path, out: Path) -> Path:
    """The native file's rows as a combined csv, followed by the same rows as us-101."""
    import pandas as pd

    from mergeirl import ngsim

    if out.exists():
        return out
    df, _ = ngsim.read_frames([native])
    df = df.rename(columns={c: f for c, f in ngsim.FIELD_OF.items()})
    for extra in ("O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement"):
        df[extra] = "NA"
    both = pd.concat([df.assign(Location="i-80"), df.assign(Location="us-101")])
    both.to_csv(out, index=False, float_format="%.3f")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=None, help="keep the simulated file here")
    parser.add_argument("--vehicles", type=int, default=None,
                        help="vehicles to simulate (default: the simulator's full size)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--csv", action="store_true", help="also time a combined csv")
    args = parser.parse_args()

    from mergeirl import ngsim
    from mergeirl.extract import extract_run

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.dir or Path(tmp) / "sim"
        folder.mkdir(parents=True, exist_ok=True)
        path, t_sim = _simulate(folder, args.vehicles, args.seed)
        size = path.stat().st_size

        ngsim.read_frames([path], chunksize=1000)  # compile/load the whitespace kernel once
        t = time.perf_counter()
        frames, stats = ngsim.read_frames([path])
        t_read = time.perf_counter() - t
        rows = stats.rows_read
        del frames

        t = time.perf_counter()
        summary = extract_run([path], Path(tmp) / "run", progress=False)
        t_extract = time.perf_counter() - t

        result = {
            "rows": rows,
            "bytes": size,
            "simulate_s": round(t_sim, 2),
            "read_s": round(t_read, 3),
            "read_rows_per_s": round(rows / t_read),
            "read_mb_per_s": round(size / t_read / 1e6, 1),
            "extract_s": round(t_extract, 3),
            "extract_rows_per_s": round(rows / t_extract),
            "extract_stages_s": summary["seconds"],
            "car_a_frames": summary["frames"],
            "states_visited": summary["states_visited"],
            "cpus": os.cpu_count(),
        }
        if args.csv:
            csv_path = _write_csv(path, folder / "combined.csv")
            t = time.perf_counter()
            _, cstats = ngsim.read_frames([csv_path])
            t_csv = time.perf_counter() - t
            result.update({
                "csv_rows_scanned": cstats.rows_scanned,
                "csv_bytes": csv_path.stat().st_size,
                "csv_read_s": round(t_csv, 3),
                "csv_scanned_rows_per_s": round(cstats.rows_scanned / t_csv),
            })
            assert cstats.rows_read == rows, (cstats.rows_read, rows)
        print(json.dumps(result, default=lambda o: o.item() if isinstance(o, np.generic) else o))


if __name__ == "__main__":
    main()
