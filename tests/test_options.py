"""The stages' options records: one source of the TOML defaults, the flags and the checks."""

from __future__ import annotations

import dataclasses
import tomllib

import pytest

from mergeirl.cli import main as cli_main
from mergeirl.config import DEFAULTS, RECORDS, Config, load_config, stage_record, write_config
from mergeirl.errors import InputError
from mergeirl.evaluate import EvaluateOptions
from mergeirl.extract import ExtractOptions
from mergeirl.options import Options
from mergeirl.report import ReportOptions
from mergeirl.sections import SectionsOptions, recorded_options, sections_run


def _all_records() -> list[type[Options]]:
    """Every record of the config, nested ones (infer.lw, infer.mcmc) included."""
    out: list[type[Options]] = [Config]
    todo = list(Config.nested().values())
    while todo:
        rec = todo.pop()
        out.append(rec)
        todo += rec.nested().values()
    return out


def test_the_toml_defaults_are_the_records_defaults():
    assert set(DEFAULTS) == {"extract", "sections", "infer", "evaluate", "report"}
    assert DEFAULTS == Config().to_table() == load_config()
    assert RECORDS["extract"] is ExtractOptions and RECORDS["sections"] is SectionsOptions
    assert RECORDS["evaluate"] is EvaluateOptions and RECORDS["report"] is ReportOptions
    for table, record in RECORDS.items():
        assert stage_record(load_config(), table) == record()
        assert DEFAULTS[table] == record().to_table()


@pytest.mark.parametrize("record", _all_records(), ids=lambda r: r.__name__)
def test_every_option_has_a_help_text_and_its_default_is_valid(record):
    for f in dataclasses.fields(record):
        assert f.metadata.get("help"), f"{record.__name__}.{f.name} has no help text"
    # the defaults pass the record's own checks, and the TOML form reads back to them
    assert record.from_table(record().to_table()) == record()


@pytest.mark.parametrize("text, key", [
    ("[infer.mcmc]\nwarmup = 0\n", "infer.mcmc.warmup"),
    ("[infer.mcmc]\ndraws = 2\n", "infer.mcmc.draws"),
    ("[sections]\nn_folds = 1\n", "sections.n_folds"),
    ("[sections]\natom = 7.0\n", "sections.atom"),  # does not tile 0-1200 ft
    ("[sections]\ntest_level = 1.0\n", "sections.test_level"),
    ("[sections]\nmin_length_ft = -5\n", "sections.min_length_ft"),
    ("[sections]\nseed = -1\n", "sections.seed"),
    ('[sections]\ninto = "next"\n', "sections.into"),
    ("[extract]\ngamma = 1.0\n", "extract.gamma"),
    ("[extract]\nn_samples = 0\n", "extract.n_samples"),
    ("[extract]\ndefault_length = 0\n", "extract.default_length"),
    ("[report]\ndpi = 0\n", "report.dpi"),
    ("[report]\ndpi = 100000\n", "report.dpi"),
    ("[report]\nmerge_section = -1\n", "report.merge_section"),
    ("[evaluate]\nfraction = 0\n", "evaluate.fraction"),
])
def test_a_config_that_validates_runs_bad_values_are_refused_naming_the_key(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: {key}:") and "\n" not in msg and "--" not in msg
    # the same value as an override names the key too (no file to prefix)
    value = tomllib.loads(text)
    for part in key.split("."):
        value = value[part]
    with pytest.raises(InputError, match=f"^{key}:"):
        load_config(None, {key: value})


def test_new_keys_load_and_the_written_config_validates_first(tmp_path):
    cfg = load_config(None, {"sections.segment_min_length_ft": 25, "report.merge_section": 1})
    assert stage_record(cfg, "sections").segment_min_length_ft == 25.0
    assert stage_record(cfg, "report").merge_section == 1
    cfg["sections"]["epsilon"] = -1.0  # changed after loading: refused before writing
    with pytest.raises(InputError, match="sections.epsilon"):
        write_config(tmp_path / "config.toml", cfg)
    assert not (tmp_path / "config.toml").exists()


def test_library_errors_name_the_option_not_the_flag(run_dir):
    with pytest.raises(InputError) as exc:
        sections_run(run_dir, min_length_ft=-1.0)
    assert str(exc.value).startswith("min_length_ft:") and "--" not in str(exc.value)
    with pytest.raises(InputError, match="^n_draws:"):
        sections_run(run_dir, n_draws=0)
    with pytest.raises(InputError, match="^unknown_key: unknown option"):
        sections_run(run_dir, unknown_key=1)
    with pytest.raises(InputError, match="^dpi:"):
        from mergeirl.report import report_run

        report_run(run_dir, dpi=0)


@pytest.mark.parametrize("method", ["splitmerge", "segment"])
def test_recorded_sections_config_gives_back_the_options(run_dir, method):
    opts = SectionsOptions(method=method, epsilon=0.25, min_length_ft=75.0, min_support=3,
                           test_level=0.0 if method == "segment" else 0.1, n_draws=20,
                           n_folds=3, segment_min_length_ft=25.0, seed=4, max_sections=3)
    res = sections_run(run_dir, options=opts)
    back = recorded_options(res["config"])
    assert back.method == method and back.seed == 4 and back.atom == opts.atom
    if method == "splitmerge":
        assert (back.epsilon, back.min_length_ft, back.min_support, back.test_level,
                back.n_draws) == (0.25, 75.0, 3, 0.1, 20)
    else:
        assert (back.n_folds, back.max_sections, back.segment_min_length_ft) == (3, 3, 25.0)


@pytest.mark.parametrize("argv, flag", [
    (["sections", "RUN", "--min-length", "-5"], "--min-length"),
    (["sections", "RUN", "--draws", "0"], "--draws"),
    (["sections", "RUN", "--folds", "1"], "--folds"),
    (["sections", "RUN", "--seed", "-2"], "--seed"),
    (["extract", "INPUT", "--run", "NEW", "--samples", "0"], "--samples"),
    (["extract", "INPUT", "--run", "NEW", "--default-length", "0"], "--default-length"),
    (["report", "RUN", "--dpi", "5000"], "--dpi"),
    (["evaluate", "RUN", "--fraction", "1.5"], "--fraction"),
    (["evaluate", "RUN", "--truth", "/no/such/truth.json"], "--truth"),
    (["run", "INPUT", "--run", "NEW", "--seed", "-1"], "--seed"),
    (["run", "INPUT", "--run", "NEW", "--truth", "/no/such/truth.json"], "--truth"),
    (["simulate", "--out", "NEW", "--sections", "0,300,200"], "--sections"),
    (["demo", "--run", "NEW", "--vehicles", "1"], "--vehicles"),
    (["demo", "--run", "NEW", "--seed", "-1"], "--seed"),
])
def test_command_line_errors_name_the_flag(tmp_path, run_dir, capsys, argv, flag):
    (tmp_path / "input.txt").write_text("1 2 3\n")
    subst = {"RUN": run_dir, "INPUT": tmp_path / "input.txt", "NEW": tmp_path / "new"}
    assert cli_main([str(subst.get(a, a)) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"error: {flag}:" in err
    assert not (tmp_path / "new").exists()  # nothing written, no config.toml


def test_run_with_a_bad_config_leaves_no_config_toml(tmp_path, capsys):
    (tmp_path / "input.txt").write_text("1 2 3\n")
    bad = tmp_path / "bad.toml"
    bad.write_text("[infer.mcmc]\nwarmup = 0\n")
    run = tmp_path / "run"
    argv = ["run", str(tmp_path / "input.txt"), "--run", str(run), "--config", str(bad)]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert "infer.mcmc.warmup" in err and str(bad) in err
    assert not (run / "config.toml").exists()


def test_the_whitened_structured_chart_samples_with_the_identity_mass_matrix():
    """scales = "fixed" is Laplace-whitened (posterior close to N(0, I)): no mass adaptation;
    the unwhitened scales = "sample" chart and the thesis's charts keep numpyro's diagonal."""
    from mergeirl.inference.options import MCMCOptions, StructuredOptions

    assert StructuredOptions().nuts_settings().adapt_mass is False
    assert StructuredOptions(scales="sample", action_prior="exchangeable"
                             ).nuts_settings().adapt_mass is True
    assert MCMCOptions().nuts_settings().adapt_mass is True


def test_a_switchs_help_says_which_way_its_flag_turns_it(capsys):
    """A boolean option has one flag: its help says the option is on (or off) by default and
    that the flag turns it off (or on), never "(default True)" beside a --no- flag."""
    for command in ("infer", "evaluate"):
        with pytest.raises(SystemExit):
            cli_main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "(default True)" not in text and "(default False)" not in text
        assert "(default )" not in text
        assert "--no-second-process fit" in text and "(on by default; this flag turns it off)" in text
    with pytest.raises(SystemExit):
        cli_main(["infer", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(off by default; this flag turns it on)" in text  # --c-free
    assert "main model's (default none)" in text  # --beside, an empty default
    assert "--divide lw, mcmc:" in text and "(default lw True, mcmc False)" in text
