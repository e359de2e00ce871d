"""No traceback reaches a user: every bad value and every damaged run file is one line and
exit code 2 (issue 17); a bug is one line and exit code 1."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from mergeirl import cli
from mergeirl import runfolder as rf
from mergeirl.cli import main as cli_main
from mergeirl.inference import compare_options, resolve


def one_line(capsys: pytest.CaptureFixture[str], argv: list[str], code: int = 2) -> str:
    capsys.readouterr()
    rc = cli_main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == code, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.fixture
def ngsim(tmp_path: Path) -> Path:
    p = tmp_path / "a.txt"
    p.write_text("1 1 2 1113433135300 66 10 0 0 15 6 2 30 0 6 0 0 0 0\n")
    return p


@pytest.mark.parametrize("cmd", ["extract", "infer", "evaluate", "sections", "run"])
def test_a_negative_seed_is_refused_and_nothing_is_written(tmp_path, capsys, ngsim, run_dir,
                                                           cmd) -> None:
    fresh = tmp_path / "new"
    argv = {"extract": ["extract", str(ngsim), "--run", str(fresh)],
            "run": ["run", str(ngsim), "--run", str(fresh)],
            "infer": ["infer", str(run_dir), "--method", "lw"],
            "evaluate": ["evaluate", str(run_dir)],
            "sections": ["sections", str(run_dir)]}[cmd]
    before = sorted(p.name for p in run_dir.iterdir())
    err = one_line(capsys, [*argv, "--seed", "-1"])
    assert "--seed: must be at least 0, got -1" in err
    assert not fresh.exists()  # run leaves no config.toml (nor a folder) behind
    assert sorted(p.name for p in run_dir.iterdir()) == before


@pytest.mark.parametrize("argv, expected", [
    (["sections", "RUN", "--epsilon", "-1"], "--epsilon: must be greater than 0"),
    (["evaluate", "RUN", "--fraction", "1"], "--fraction: must be less than 1"),
    (["infer", "RUN", "--method", "mcmc", "--chains", "0"], "--chains: must be at least 1"),
    (["infer", "RUN", "--method", "lw", "--samples", "0"], "--samples: must be at least 1"),
    (["report", "RUN", "--dpi", "100000", "--quiet"], "--dpi: must be at most"),
    (["report", "RUN", "--merge-section", "7", "--quiet"], "merge_section: 7 is not a section"),
    (["predict", "RUN", "--y", "1200.5", "--gap", "1", "--relvel", "0"], "outside the road"),
    (["predict", "RUN", "--y", "nan", "--gap", "1", "--relvel", "0"], "finite"),
])
def test_values_out_of_range(shared_run_dir, capsys, argv, expected) -> None:
    err = one_line(capsys, [str(shared_run_dir) if a == "RUN" else a for a in argv])
    assert expected in err


@pytest.mark.parametrize("y", ["0", "1200"])
def test_predict_takes_both_ends_of_the_road(shared_run_dir, capsys, y) -> None:
    """The help says 0-1200 ft: both ends are inclusive (1200 is in the last section)."""
    capsys.readouterr()
    assert cli_main(["predict", str(shared_run_dir), "--y", y, "--gap", "30", "--relvel", "0",
                     "--json"]) == 0
    section = json.loads(capsys.readouterr().out)["section"]
    assert section == (0 if y == "0" else 2)


@pytest.mark.parametrize("body", ['gap_edges = [0, "a", 14]', 'gap_edges = "14"',
                                  "gap_range = [1]", "statespace = 3", "gap_edges = [true]"])
def test_a_bad_statespace_file_is_one_line(tmp_path, capsys, ngsim, body) -> None:
    toml = tmp_path / "ss.toml"
    toml.write_text(body + "\n")
    err = one_line(capsys, ["extract", str(ngsim), "--run", str(tmp_path / "r"),
                            "--statespace", str(toml)])
    assert str(toml) in err and not (tmp_path / "r").exists()


def test_a_folder_as_statespace(tmp_path, capsys, ngsim) -> None:
    err = one_line(capsys, ["extract", str(ngsim), "--run", str(tmp_path / "r"),
                            "--statespace", str(tmp_path)])
    assert "a folder, not a state space" in err


@pytest.mark.parametrize("name, damage, argv, expected", [
    (rf.MDP_NPZ, "truncate", ["sections", "RUN", "--quiet"], "mdp.npz: cannot read"),
    (rf.POSTERIOR_NPZ, "truncate", ["predict", "RUN", "--y", "5", "--gap", "1", "--relvel", "0"],
     "posterior.npz: cannot read"),
    (rf.POSTERIOR_NPZ, "truncate", ["report", "RUN", "--quiet"], "posterior.npz: cannot read"),
    (rf.SUMMARY_JSON, "[1, 2]", ["evaluate", "RUN", "--quiet"], "not a JSON object"),
    (rf.SUMMARY_JSON, "[1, 2]", ["report", "RUN", "--quiet"], "not a JSON object"),
    (rf.SUMMARY_JSON, '{"method": "lw"}', ["evaluate", "RUN", "--quiet"], "no 'settings'"),
    (rf.SECTIONS_JSON, '"bounds"', ["infer", "RUN", "--method", "lw", "--samples", "4"],
     "not a JSON object"),
    (rf.SECTIONS_JSON, '{"method": "splitmerge"}', ["infer", "RUN", "--method", "lw"],
     "no 'bounds'"),
    (rf.SECTIONS_JSON, '{"bounds": [[0, "x"]]}', ["evaluate", "RUN", "--quiet"],
     "sections.json"),
    (rf.MDP_JSON, '{"statespace": 3}', ["sections", "RUN", "--quiet"], "'statespace'"),
    (rf.TRAJECTORIES, "truncate", ["sections", "RUN", "--quiet"], "cannot read parquet"),
])
def test_a_damaged_run_file_is_one_line(tmp_path, capsys, shared_run_dir, name, damage, argv,
                                        expected) -> None:
    run = tmp_path / "run"
    shutil.copytree(shared_run_dir, run)
    path = run / name
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    else:
        path.write_text(damage)
    err = one_line(capsys, [str(run) if a == "RUN" else a for a in argv])
    assert name in err and expected in err


def test_the_model_comparison_follows_warmup_and_draws() -> None:
    cheap = compare_options(resolve(model="thesis", method="mcmc", warmup=20, draws=10))
    assert cheap is not None and (cheap.mcmc.warmup, cheap.mcmc.draws) == (20, 10)
    # a long main fit keeps the comparison's own short fits
    cheap = compare_options(resolve(model="thesis", method="mcmc", warmup=500, draws=500))
    assert cheap is not None and (cheap.mcmc.warmup, cheap.mcmc.draws) == (60, 30)


def test_a_bug_is_one_line_and_exit_1(monkeypatch, capsys, shared_run_dir) -> None:
    import mergeirl.commands.predict as cmd

    def broken(args):  # type: ignore[no-untyped-def]
        raise ZeroDivisionError("oops")

    monkeypatch.setattr(cmd, "main", broken)
    err = one_line(capsys, ["predict", str(shared_run_dir), "--y", "1", "--gap", "1",
                            "--relvel", "0"], code=1)
    assert err == ("mergeirl predict: internal error: ZeroDivisionError: oops "
                   "(set MERGEIRL_DEBUG=1 for the traceback)")
    monkeypatch.setenv("MERGEIRL_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        cli.main(["predict", str(shared_run_dir), "--y", "1", "--gap", "1", "--relvel", "0"])
