"""Provenance between stages and atomic stages (issue 17).

Every stage records what it was made from; a stale input (another extract, another state
space, other sections, another posterior) is refused with one line naming the stages to
re-run, or re-run by ``mergeirl run``; a stage that fails or is killed midway leaves every
file of the run folder byte-identical.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

from mergeirl import io, provenance
from mergeirl import runfolder as rf
from mergeirl.cli import main as cli_main
from mergeirl.extract import extract_run
from mergeirl.inference import infer_run
from mergeirl.sections import sections_run

# a few dozen likelihood-weighting samples: the low-ESS warning is expected
pytestmark = pytest.mark.filterwarnings("ignore:likelihood weighting")


def write_ngsim(path: Path, seed: int = 0, n_vehicles: int = 12, frames: int = 420) -> Path:
    """A small native NGSIM file: a platoon of lane-6 vehicles, each following the one ahead."""
    rng = np.random.default_rng(seed)
    where: dict[tuple[int, int], float] = {}
    rows = []
    for v in range(1, n_vehicles + 1):
        start, y, vel = 1 + 12 * (v - 1), 0.0, 30.0 + rng.normal(0, 2)
        for k in range(frames):
            acc = float(np.clip(rng.normal(0, 3), -10, 10))
            vel = max(vel + 0.1 * acc, 1.0)
            y += 0.1 * vel
            where[(v, start + k)] = y
            rows.append((v, start + k, acc, y, vel))
    lines = []
    for v, f, acc, y, vel in rows:
        lead = where.get((v - 1, f))
        head = lead - y + 15.0 if lead is not None else 0.0
        lines.append(f"{v} {f} {frames} {1113433135300 + 100 * f} 66.000 {y:.3f} 6042062.000 "
                     f"2133022.000 15.000 6.000 2 {vel:.3f} {acc:.3f} 6 "
                     f"{v - 1 if lead is not None else 0} 0 {head:.3f} 0.000")
    path.write_text("\n".join(lines) + "\n")
    return path


def build(folder: Path, seed: int = 0) -> Path:
    """extract (20 transition samples), sections (no neighbour test), infer (lw, 64 samples)."""
    folder.mkdir(parents=True, exist_ok=True)
    src = write_ngsim(folder / "a.txt", seed=seed)
    run = folder / "run"
    extract_run([src], run, n_samples=20, progress=False)
    sections_run(run, test_level=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the low-ESS warning of 64 samples
        infer_run(run, method="lw", samples=64, progress=False)
    return run


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build(tmp_path_factory.mktemp("prov"))


@pytest.fixture
def run(built: Path, tmp_path: Path) -> Path:
    """A fresh copy of the built run folder (and its NGSIM file beside it)."""
    shutil.copytree(built.parent, tmp_path / "copy")
    return tmp_path / "copy" / "run"


def hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (hidden ones included)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = cli_main(list(argv))
    err = capsys.readouterr().err.strip()
    return rc, err


def refused(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    rc, err = cli(capsys, *argv)
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# -- records -----------------------------------------------------------------------------------

def test_every_stage_records_the_hashes_of_what_it_read(run: Path) -> None:
    def blake(p: Path) -> str:
        return "blake2b:" + hashlib.blake2b(p.read_bytes(), digest_size=32).hexdigest()

    ext = io.read_json(run / rf.EXTRACT_JSON)["provenance"]
    (src,) = ext["sources"]
    assert src["digest"] == blake(run.parent / "a.txt")
    assert Path(src["path"]).is_absolute() and Path(src["path"]).name == "a.txt"
    assert ext["outputs"] == {n: blake(run / n) for n in (rf.MDP_JSON, rf.MDP_NPZ,
                                                          rf.TRAJECTORIES)}
    assert ext["settings"]["options"]["n_samples"] == 20
    sec = io.read_json(run / rf.SECTIONS_JSON)["provenance"]
    assert sec["inputs"] == {n: blake(run / n) for n in (rf.TRAJECTORIES, rf.MDP_NPZ, rf.MDP_JSON)}
    assert sec["settings"]["options"]["test_level"] == 0.0
    inf = io.read_json(run / rf.SUMMARY_JSON)["provenance"]
    assert inf["inputs"][rf.SECTIONS_JSON] == blake(run / rf.SECTIONS_JSON)
    assert inf["outputs"][rf.POSTERIOR_NPZ] == blake(run / rf.POSTERIOR_NPZ)
    assert inf["settings"]["method"] == "lw" and inf["settings"]["lw"]["samples"] == 64
    assert not list(run.glob(io.STAGING_PREFIX + "*"))


# -- a stale input is refused, per stage ----------------------------------------------------------

def test_sections_refuses_trajectories_changed_since_extract(run: Path, capsys) -> None:
    traj = rf.load_trajectories(run)
    io.write_parquet(run / rf.TRAJECTORIES, traj.iloc[: len(traj) // 2])
    before = hashes(run)
    err = refused(capsys, "sections", str(run), "--quiet")
    assert "trajectories.parquet is not the file `mergeirl extract` wrote" in err
    assert err.endswith("re-run `mergeirl extract`")
    assert hashes(run) == before


@pytest.mark.parametrize("argv", [
    ["infer", "RUN", "--method", "lw", "--samples", "8", "--no-progress"],
    ["evaluate", "RUN", "--quiet"],
    ["predict", "RUN", "--y", "100", "--gap", "30", "--relvel", "0"],
    ["report", "RUN", "--quiet"],
])
def test_another_state_space_is_refused_downstream(run: Path, capsys, argv) -> None:
    """Re-extracting with another state space (187 states) makes sections and posterior
    stale: every later stage refuses them instead of reading them."""
    extract_run([run.parent / "a.txt"], run, n_samples=20, statespace="fine", progress=False)
    before = hashes(run)
    err = refused(capsys, *[str(run) if a == "RUN" else a for a in argv])
    assert "sections.json was made from another extract: re-run `mergeirl sections`" in err
    if argv[0] != "infer":
        assert "then `mergeirl infer`" in err
    assert hashes(run) == before


def test_other_sections_make_the_posterior_stale(run: Path, capsys) -> None:
    sections_run(run, method="segment")
    for argv in (["predict", str(run), "--y", "100", "--gap", "30", "--relvel", "0"],
                 ["evaluate", str(run), "--quiet"], ["report", str(run), "--quiet"]):
        err = refused(capsys, *argv)
        assert "posterior.npz was made from other sections: re-run `mergeirl infer`" in err
    # infer itself reads the new sections: it runs, and predict answers again
    assert cli(capsys, "infer", str(run), "--method", "lw", "--samples", "8",
               "--no-progress")[0] == 0
    assert cli(capsys, "predict", str(run), "--y", "100", "--gap", "30", "--relvel", "0")[0] == 0


def test_report_refuses_an_evaluation_of_another_posterior(run: Path, capsys) -> None:
    from mergeirl.evaluate import evaluate_run

    # the run's own model and the baselines only: quick
    evaluate_run(run, models="none", unseen=False, calibrate=False, progress=False)
    assert cli(capsys, "infer", str(run), "--method", "lw", "--samples", "8", "--seed", "5",
               "--no-progress")[0] == 0
    err = refused(capsys, "report", str(run), "--quiet")
    assert "evaluation.json was made from another posterior: re-run `mergeirl evaluate`" in err


def test_a_replaced_posterior_is_refused(run: Path, capsys) -> None:
    post = rf.load_npz(run / rf.POSTERIOR_NPZ)
    post["policy"] = np.full_like(post["policy"], 1 / 7)
    io.save_npz(run / rf.POSTERIOR_NPZ, **post)
    err = refused(capsys, "predict", str(run), "--y", "100", "--gap", "30", "--relvel", "0")
    assert "posterior.npz is not the file `mergeirl infer` wrote" in err


def test_files_without_records_are_not_checked(run: Path, capsys) -> None:
    """Files without records (written by hand or by older versions) are not checked."""
    (run / rf.SUMMARY_JSON).unlink()
    extract_run([run.parent / "a.txt"], run, n_samples=21, progress=False)
    (run / rf.SECTIONS_JSON).unlink()
    rc, err = cli(capsys, "predict", str(run), "--y", "100", "--gap", "30", "--relvel", "0")
    assert rc == 0, err


# -- run re-runs exactly the stale stages -------------------------------------------------------

@pytest.mark.slow
def test_run_is_make_like(tmp_path: Path, capsys) -> None:
    src = write_ngsim(tmp_path / "a.txt")
    cfg = tmp_path / "c.toml"
    cfg.write_text('[extract]\nn_samples = 20\n[sections]\ntest_level = 0.0\n'
                   '[infer]\nmethod = "lw"\n[infer.lw]\nsamples = 32\n[report]\ndpi = 30\n'
                   '[evaluate]\nmodels = "none"\nunseen = false\ncalibrate = false\n')
    run = tmp_path / "run"

    def go(config: Path) -> list[str]:
        rc, err = cli(capsys, "run", str(src), "--run", str(run), "--config", str(config))
        assert rc == 0, err
        return [ln.split("]")[1].split()[0].rstrip(":") for ln in err.splitlines()
                if ln.startswith("[") and "skipped" in ln]

    assert go(cfg) == []
    assert go(cfg) == ["extract", "sections", "infer", "evaluate", "report"]
    cfg2 = tmp_path / "c2.toml"
    cfg2.write_text(cfg.read_text().replace("samples = 32", "samples = 40"))
    assert go(cfg2) == ["extract", "sections"]
    assert io.read_json(run / rf.SUMMARY_JSON)["samples"] == 40
    write_ngsim(src, seed=1)  # other data in the same file: everything is remade
    assert go(cfg2) == []


# -- atomic stages ------------------------------------------------------------------------------

def test_a_failing_infer_leaves_the_folder_byte_identical(run: Path, monkeypatch) -> None:
    before = hashes(run)
    real = io.write_json

    def fail_on_summary(path, obj, **kw):  # type: ignore[no-untyped-def]
        if Path(path).name == rf.SUMMARY_JSON:
            raise RuntimeError("disk full")
        return real(path, obj, **kw)

    monkeypatch.setattr(io, "write_json", fail_on_summary)
    with pytest.raises(RuntimeError, match="disk full"):
        infer_run(run, method="lw", samples=16, seed=9, progress=False)
    assert hashes(run) == before


def test_a_failing_extract_and_report_leave_the_folder_byte_identical(run: Path,
                                                                      monkeypatch) -> None:
    import mergeirl.extract as ex
    import mergeirl.report as rep

    before = hashes(run)
    real = ex.write_json

    def fail(path, obj, **kw):  # type: ignore[no-untyped-def]
        if Path(path).name == rf.EXTRACT_JSON:  # after the parquet, mdp.npz and mdp.json
            raise RuntimeError("boom")
        return real(path, obj, **kw)

    monkeypatch.setattr(ex, "write_json", fail)
    with pytest.raises(RuntimeError):
        extract_run([run.parent / "a.txt"], run, n_samples=25, progress=False)
    assert hashes(run) == before

    calls = []
    real_png = rep.F.png_bytes

    def third_fails(*a, **kw):  # type: ignore[no-untyped-def]
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("boom")
        return real_png(*a, **kw)

    monkeypatch.setattr(rep.F, "png_bytes", third_fails)
    with pytest.raises(RuntimeError):
        rep.report_run(run, dpi=20, progress=False)
    assert hashes(run) == before and len(calls) == 3


_KILLED = """
import os, signal, sys, warnings
warnings.simplefilter("ignore")
from pathlib import Path
from mergeirl import io
from mergeirl.inference import infer_run
real = io.{target}
def killer(*a, **kw):
    {body}
io.{target} = killer
infer_run(Path(sys.argv[1]), method="lw", samples=16, seed=9, progress=False)
"""


def _kill_in(run: Path, target: str, body: str) -> None:
    code = textwrap.dedent(_KILLED).format(target=target, body=body)
    proc = subprocess.run([sys.executable, "-c", code, str(run)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr


def test_a_killed_stage_leaves_the_folder_byte_identical(run: Path) -> None:
    before = {k: v for k, v in hashes(run).items()}
    # killed after posterior.npz and posterior_model-thesis.npz were written
    _kill_in(run, "_save_npz", "out = real(*a, **kw)\n"
             "    if Path(a[0]).name.startswith('posterior_model'):\n"
             "        os.kill(os.getpid(), signal.SIGKILL)\n"
             "    return out")
    after = hashes(run)
    left = [k for k in after if k.startswith(io.STAGING_PREFIX)]
    assert left, "the killed stage's staging folder is where the kill left it"
    assert {k: v for k, v in after.items() if k not in left} == before
    assert io.clean_staging(run)  # what every stage does when it starts
    assert hashes(run) == before


def test_a_kill_during_the_commit_is_finished_at_the_next_start(run: Path) -> None:
    before = hashes(run)
    _kill_in(run, "_apply", "os.kill(os.getpid(), signal.SIGKILL)")
    assert {k: v for k, v in hashes(run).items() if not k.startswith(io.STAGING_PREFIX)} == before
    io.clean_staging(run)
    assert not list(run.glob(io.STAGING_PREFIX + "*"))
    summary = io.read_json(run / rf.SUMMARY_JSON)
    assert summary["seed"] == 9  # the killed stage's results, moved into place whole
    assert summary["provenance"]["outputs"][rf.POSTERIOR_NPZ] == provenance.file_digest(
        run / rf.POSTERIOR_NPZ)


def test_a_stage_reads_what_it_wrote_itself(tmp_path: Path) -> None:
    run = tmp_path / "r"
    with io.staging(run, "test"):
        io.write_json(run / "x.json", {"a": 1})
        assert io.read_json(run / "x.json")["a"] == 1
        assert not (run / "x.json").exists()
        io.remove(run / "x.json")
        io.write_json(run / "y.json", {"b": 2})
    assert not (run / "x.json").exists() and io.read_json(run / "y.json")["b"] == 2
    assert sorted(p.name for p in run.iterdir()) == ["y.json"]


def test_another_process_staging_folder_is_left_alone(tmp_path: Path) -> None:
    live = tmp_path / f"{io.STAGING_PREFIX}infer-{os.getppid()}-abcd"
    dead = tmp_path / f"{io.STAGING_PREFIX}infer-999999999-abcd"
    for f in (live, dead):
        f.mkdir()
        (f / "posterior.npz").write_bytes(b"x")
    assert io.clean_staging(tmp_path) == [dead.name]
    assert live.exists() and not dead.exists()
