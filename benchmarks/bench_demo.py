"""Benchmark: the demo's wall time, stage by stage, with and without the second process.

    python benchmarks/bench_demo.py [--variants on,off] [--vehicles N] [--out DIR]

Each variant runs ``mergeirl.pipeline.demo`` (the demo's settings) in a fresh interpreter,
``on`` with ``second_process = true`` in ``[infer]`` and ``[evaluate]`` (the default: the
thesis's fits in a second process, :class:`mergeirl.inference.backends.SideProcess`),
``off`` with both false.  Prints JSON: each variant's total and per-stage seconds (from the
stages' progress lines) and whether the variants' held-out and unseen-cell scores are the
same numbers.  Run on a quiet machine: the two variants share nothing but the machine.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CODE = """
import sys
from mergeirl.pipeline import demo, demo_config
cfg = demo_config()
on = sys.argv[2] == "on"
cfg["infer"]["second_process"] = on
cfg["evaluate"]["second_process"] = on
n = int(sys.argv[3]) if sys.argv[3] != "0" else None
demo(sys.argv[1], config=cfg, n_vehicles=n, progress=True)
"""
# the infer stage's title names its model and method: "[4/6] infer (structured, mcmc) done in"
STAGE = re.compile(r"^\[\d/\d\] (\w+)(?: \([^)]*\))? done in ([0-9.]+) s", re.M)


def _run(folder: Path, variant: str, vehicles: int) -> dict:
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", CODE, str(folder), variant, str(vehicles)],
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{variant}: the demo failed:\n{done.stderr[-3000:]}")
    stages = {m.group(1): float(m.group(2)) for m in STAGE.finditer(done.stderr)}
    return {"wall_seconds": round(wall, 1), "stages": stages}


def _scores(folder: Path) -> dict:
    ev = json.loads((folder / "evaluation.json").read_text())
    return {"heldout": ev["heldout"], "cv": ev["cv"]["scores"],
            "unseen": ev["unseen_cells"]["scores"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", default="on,off")
    p.add_argument("--vehicles", type=int, default=0, help="0: the demo's")
    p.add_argument("--out", default=None, help="keep the run folders here")
    a = p.parse_args()
    base = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench-demo-"))
    out: dict = {"vehicles": a.vehicles or "demo", "variants": {}}
    scores = {}
    for variant in [v.strip() for v in a.variants.split(",") if v.strip()]:
        if variant not in ("on", "off"):
            raise SystemExit(f"--variants: on or off, got {variant!r}")
        folder = base / variant
        out["variants"][variant] = _run(folder, variant, a.vehicles)
        scores[variant] = _scores(folder)
    if len(scores) == 2:
        out["same_numbers"] = scores["on"] == scores["off"]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
