"""The config (thesis defaults, validation, TOML round trip) and the run / demo commands."""

from __future__ import annotations

import tomllib

import pytest

from mergeirl.cli import main as cli_main
from mergeirl.config import (
    DEFAULTS,
    infer_options,
    load_config,
    set_seed,
    stage_options,
    to_toml,
    write_config,
)
from mergeirl.errors import InputError


def test_defaults_are_the_thesis_values():
    cfg = load_config()
    assert cfg["extract"]["lane"] == 6 and cfg["extract"]["location"] == "i-80"
    assert cfg["extract"]["statespace"] == "thesis" and cfg["extract"]["n_samples"] == 1000
    assert cfg["extract"]["gamma"] == 0.99
    assert cfg["sections"]["method"] == "splitmerge"
    assert (cfg["sections"]["epsilon"], cfg["sections"]["delta"], cfg["sections"]["atom"]) == (0.2, 0.32, 2.5)
    assert cfg["infer"]["method"] == "mcmc"
    assert cfg["infer"]["lw"]["samples"] == 500_000 and cfg["infer"]["lw"]["divide"] is True
    assert cfg["evaluate"]["fraction"] == 0.2
    # a fresh copy every time: changing one does not change the defaults
    cfg["extract"]["lane"] = 5
    assert load_config()["extract"]["lane"] == 6 and DEFAULTS["extract"]["lane"] == 6


def test_defaults_match_the_stage_functions():
    """The config's defaults are the stages' own: each table is its stage's options record
    (one source), and each stage function takes every key of its table as an override of
    that record, repeating none of the defaults (a change in one shows up everywhere)."""
    import dataclasses
    import inspect

    from mergeirl.config import RECORDS
    from mergeirl.evaluate import evaluate_run
    from mergeirl.extract import extract_run
    from mergeirl.inference.options import InferOptions
    from mergeirl.report import report_run
    from mergeirl.sections import sections_run

    cfg = load_config()
    for table, record in RECORDS.items():
        assert cfg[table] == record().to_table() == DEFAULTS[table], table
    checks = [(extract_run, "extract"), (sections_run, "sections"), (evaluate_run, "evaluate"),
              (report_run, "report")]
    for fn, table in checks:
        params = inspect.signature(fn).parameters
        assert params["options"].default is None, fn.__name__
        assert any(p.kind is p.VAR_KEYWORD for p in params.values()), fn.__name__
        fields = {f.name for f in dataclasses.fields(RECORDS[table])}
        for key, value in stage_options(cfg, table).items():
            assert key in fields, f"{fn.__name__} has no option {key}"
            assert key not in params, f"{fn.__name__}({key}=...) repeats a default"
            assert getattr(RECORDS[table](), key) == value, f"{table}.{key}"
    # the default model is the structured one; lw fits only the thesis's model, so selects it
    for method, model, table in (("lw", "thesis", "lw"), ("mcmc", "structured", "structured")):
        opts = infer_options(cfg, method)[1]
        assert opts == {"model": model, "seed": 0, **getattr(InferOptions(), table).to_dict()}


def test_file_and_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[extract]\nlane = 5\n[infer]\nmethod = "lw"\n[infer.lw]\nsamples = 2000\n'
                 "[sections]\nepsilon = 1\n")
    cfg = load_config(p, {"infer.lw.samples": 300, "evaluate.seed": None, "sections.min_support": 5})
    assert cfg["extract"]["lane"] == 5 and cfg["infer"]["lw"]["samples"] == 300
    assert cfg["sections"]["epsilon"] == 1.0 and isinstance(cfg["sections"]["epsilon"], float)
    assert cfg["evaluate"]["seed"] == 0  # None = not given
    method, opts = infer_options(cfg)
    assert method == "lw" and opts["samples"] == 300 and opts["seed"] == 0
    assert opts["workers"] is None and opts["scheduler"] is None  # unset -> automatic
    assert stage_options(cfg, "evaluate")["truth"] is None
    assert stage_options(cfg, "sections")["min_support"] == 5
    assert stage_options(load_config(), "sections")["min_support"] is None  # "auto"
    again = load_config(None, {"infer.lw.workers": 2})
    assert infer_options(again, "lw")[1]["workers"] == 2
    set_seed(cfg, 7)
    assert {cfg[t]["seed"] for t in ("extract", "sections", "infer", "evaluate")} == {7}


@pytest.mark.parametrize("text, key", [
    ("[extract]\nlanes = 5\n", "extract.lanes"),
    ("[extrct]\nlane = 5\n", "extrct"),
    ('[extract]\nlane = "6"\n', "extract.lane"),
    ("[extract]\nlane = 6.5\n", "extract.lane"),
    ("[infer.lw]\ndivide = 1\n", "infer.lw.divide"),
    ('[infer]\nmethod = "magic"\n', "infer.method"),
    ("[infer]\nlw = 3\n", "infer.lw"),
    ("[evaluate]\nfraction = 1.0\n", "evaluate.fraction"),
    ("[sections]\nepsilon = -0.1\n", "sections.epsilon"),
    ("[extract]\nlane = [6]\n", "extract.lane"),
    ("lane = 6\n", "lane"),
    ("[extract\n", "not valid TOML"),
    ('[sections]\nmethod = "kmeans"\n', "sections.method"),
    ('[infer.lw]\nproposal = "magic"\n', "infer.lw.proposal"),
    ('[infer.mcmc]\nworkers = "many"\n', "infer.mcmc.workers"),
    ("[infer.mcmc]\nmax_tree_depth = 0\n", "infer.mcmc.max_tree_depth"),
    ("[infer.mcmc]\nmax_tree_depth = 16\n", "infer.mcmc.max_tree_depth"),
])
def test_bad_config_names_the_key(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert key in msg and str(p) in msg and "\n" not in msg


def test_missing_config_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_config(tmp_path / "none.toml")


def test_resolved_config_round_trips_through_tomllib(tmp_path):
    cfg = load_config(None, {"evaluate.truth": 'a "quoted"\\path\n.json', "report.dpi": 90})
    text = to_toml(cfg)
    assert tomllib.loads(text) == cfg
    path = write_config(tmp_path / "config.toml", cfg)
    assert tomllib.loads(path.read_text()) == cfg
    assert load_config(path) == cfg  # the written file is itself a valid config
    assert to_toml({"x": {"f": 1e-20, "g": 3.0, "i": -2, "b": False}}).count("\n") == 5


@pytest.mark.parametrize("argv", [
    ["run"],
    ["run", "/no/such/file.txt", "--run", "RUN"],
    ["run", "INPUT", "--run", "RUN", "--config", "/no/such.toml"],
    ["run", "INPUT", "--run", "RUN", "--config", "BADCFG"],
    ["run", "INPUT", "--run", "RUN", "--method", "magic"],
    ["run", "INPUT", "--run", "RUN", "--seed", "x"],
    ["run", "INPUT", "--run", "FILE"],
    ["run", "INPUT"],
    ["demo", "--method", "magic"],
    ["demo", "--vehicles", "1", "--run", "RUN"],
    ["demo", "--run", "FILE"],
    ["demo", "--config", "BADCFG", "--run", "RUN"],
    ["demo", "--seed", "1.5"],
])
def test_run_and_demo_bad_arguments(tmp_path, capsys, argv):
    (tmp_path / "input.txt").write_text("1 2 3\n")
    (tmp_path / "bad.toml").write_text("[infer]\nsamples = 3\n")
    (tmp_path / "afile").write_text("")
    subst = {"INPUT": tmp_path / "input.txt", "RUN": tmp_path / "run", "BADCFG": tmp_path / "bad.toml",
             "FILE": tmp_path / "afile"}
    argv = [str(subst.get(a, a)) for a in argv]
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(cli_main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "error" in err


@pytest.mark.filterwarnings("ignore:likelihood weighting")
def test_demo_then_run_from_files_to_findings(tmp_path, capsys):
    """End to end on a small simulation: demo writes every stage's file, the resolved config
    and the report; `mergeirl run` on the same file with a config reproduces the section
    bounds (same seeds) and honours the config."""
    import json

    from mergeirl.pipeline import demo

    # the comparison's IRL fits are tested in test_generalise; here the cheap baselines
    cfg = load_config(None, {"infer.lw.samples": 400, "evaluate.models": "bc,bc_pooled,uniform"})
    report = demo(tmp_path / "demo", seed=3, method="lw", n_vehicles=60, config=cfg, progress=False)
    run = tmp_path / "demo"
    assert report == run / "report.html" and report.exists()
    for name in ("trajectories.parquet", "mdp.npz", "mdp.json", "extract.json", "sections.json",
                 "posterior.npz", "summary.json", "evaluation.json", "config.toml",
                 "fig4_10_policies.png", "data/truth.json"):
        assert (run / name).exists(), name
    resolved = tomllib.loads((run / "config.toml").read_text())
    assert resolved["infer"]["method"] == "lw" and resolved["infer"]["lw"]["samples"] == 400
    assert resolved["extract"]["seed"] == 3 and resolved["evaluate"]["truth"].endswith("truth.json")
    evaluation = json.loads((run / "evaluation.json").read_text())
    assert set(evaluation["heldout"]) >= {"model", "uniform", "empirical", "pooled", "truth"}
    assert evaluation["truth"]["count_difference"] is not None

    cfg_file = tmp_path / "my.toml"
    cfg_file.write_text('[infer]\nmethod = "lw"\nseed = 3\n[infer.lw]\nsamples = 300\n'
                        "[extract]\nseed = 3\n[sections]\nseed = 3\n[report]\ndpi = 40\n"
                        '[evaluate]\nmodels = "none"\n')
    again = tmp_path / "again"
    capsys.readouterr()  # what demo() printed
    assert cli_main(["run", str(run / "data" / "trajectories-sim.txt"), "--run", str(again),
                     "--config", str(cfg_file), "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == str(again / "report.html")
    # 300 prior samples are degenerate: the infer stage's warning, once, as one line
    warned = [line for line in captured.err.splitlines() if "effective sample size" in line]
    assert len(warned) == 1 and warned[0].startswith("warning: likelihood weighting")
    a = json.loads((run / "sections.json").read_text())["bounds"]
    b = json.loads((again / "sections.json").read_text())["bounds"]
    assert a == b
    assert json.loads((again / "summary.json").read_text())["samples"] == 300
    assert tomllib.loads((again / "config.toml").read_text())["report"]["dpi"] == 40
    assert json.loads((again / "evaluation.json").read_text())["truth"] is None  # none given


@pytest.mark.slow
def test_demo_command_produces_the_report_and_the_model_matches_the_truth(tmp_path):
    """The README's demo (`mergeirl demo`, default data and model) ends with the report's
    path; its structured model converges (no warning), the thesis's model is fitted beside
    it, and on the simulated 3-section data the model fitted on the training vehicles beats
    uniform and pooled on the held-out vehicles and is within 2% of the true policies'
    log-likelihood per step on the same vehicles."""
    import json
    import subprocess
    import sys

    run = tmp_path / "demo"
    # a fresh interpreter, as a user runs it (and without the state the suite's other tests
    # leave in this one, in which the demo ran a fifth slower)
    captured = subprocess.run([sys.executable, "-m", "mergeirl", "demo", "--run", str(run)],
                              capture_output=True, text=True, timeout=1500)
    assert captured.returncode == 0, captured.stderr[-3000:]
    assert captured.stdout.strip().splitlines()[-1] == str(run / "report.html")
    assert "[5/5] report done" in captured.stderr  # progress, one line per stage
    assert "not converged" not in captured.stderr
    assert not [ln for ln in captured.stderr.splitlines() if ln.startswith("warning:")]
    assert (run / "report.html").stat().st_size > 100_000

    ev = json.loads((run / "evaluation.json").read_text())
    h = ev["heldout"]
    assert ev["method"] == "mcmc"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["model"] == "structured" and summary["diagnostics"]["converged"] is True
    assert "thesis" in summary["beside"] and (run / "posterior_model-thesis.npz").exists()
    assert h["model"] > h["uniform"] and h["model"] > h["pooled"]
    assert (h["truth"] - h["model"]) / abs(h["truth"]) < 0.02
    assert ev["truth"]["policy_error"]["model"] < ev["truth"]["policy_error"]["pooled"]
    # every compared model scored on the same vehicles, with standard errors
    assert set(ev["cv"]["scores"]) >= {"structured", "smooth_bc", "thesis", "bc", "truth"}
    assert ev["calibration"]["model"] == "structured" and ev["calibration"]["cells"] > 50
    assert ev["split"]["test_vehicles"] >= 100


def test_a_demo_config_file_changes_only_the_keys_it_sets(tmp_path):
    from mergeirl.config import load_config
    from mergeirl.pipeline import DEMO_SETTINGS, demo_config

    expected = load_config()  # the defaults with the demo's own settings, written out
    expected["infer"]["beside"] = "thesis"
    expected["infer"]["mcmc"]["warmup"] = 100
    expected["evaluate"].update(refit_chains=2, refit_warmup=100, refit_draws=150)
    assert demo_config() == expected
    f = tmp_path / "demo.toml"
    f.write_text("[infer.structured]\nhold_frames = 3\n[evaluate]\nrefit_draws = 50\n")
    cfg = demo_config(f)
    assert cfg["infer"]["structured"]["hold_frames"] == 3
    assert cfg["evaluate"]["refit_draws"] == 50  # the file's key wins
    assert cfg["evaluate"]["refit_chains"] == DEMO_SETTINGS["evaluate"]["refit_chains"]
    assert cfg["infer"]["beside"] == "thesis" and cfg["infer"]["mcmc"]["warmup"] == 100
    assert load_config(f)["evaluate"]["refit_chains"] == 0  # a run's config: no demo settings
    f.write_text('[infer]\nbeside = ""\n')  # the file can set a demo key back
    assert demo_config(f)["infer"]["beside"] == ""
    f.write_text("[evaluate]\nrefit_draws = -1\n")
    with pytest.raises(InputError, match=r"demo\.toml: evaluate\.refit_draws"):
        demo_config(f)
