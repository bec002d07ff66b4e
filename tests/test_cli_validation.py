"""``rfswarm reproduce`` and ``rfswarm closed-loop`` refuse bad flag values and combinations as
usage errors (exit status 2, one error line naming the flag, no traceback) before doing any work, a
library ``ValueError`` during a run is a one-line error too, and summary.json is strict JSON."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from rfswarm import cli
from rfswarm.cli import main, strict_json, write_summary


def strict_loads(text: str):
    """``json.loads`` that refuses NaN, Infinity and -Infinity (as strict parsers do)."""

    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


# (subcommand, flags, the flag the error must name)
BAD = [
    ("reproduce", ["--agents", "0"], "--agents"),
    ("reproduce", ["--agents", "-3"], "--agents"),
    ("reproduce", ["--agents", "2.5"], "--agents"),
    ("reproduce", ["--agents", "abc"], "--agents"),
    ("reproduce", ["--seed", "-1"], "--seed"),
    ("reproduce", ["--seed", "1.5"], "--seed"),
    ("reproduce", ["--dt", "-1"], "--dt"),
    ("reproduce", ["--dt", "0"], "--dt"),
    ("reproduce", ["--dt", "nan"], "--dt"),
    ("reproduce", ["--dt", "inf"], "--dt"),
    ("reproduce", ["--duration", "nan"], "--duration"),
    ("reproduce", ["--duration", "-5"], "--duration"),
    ("reproduce", ["--duration", "1e400"], "--duration"),
    ("reproduce", ["--duration", "3"], "--duration"),  # less than half a step of dt = 10 s
    ("reproduce", ["--dt", "1e-300", "--duration", "1e300"], "--duration"),  # too many steps
    ("reproduce", ["--ilqr-max-iter", "0"], "--ilqr-max-iter"),
    ("reproduce", ["--ilqr-max-iter", "ten"], "--ilqr-max-iter"),
    ("reproduce", ["--design-point", "middle"], "--design-point"),
    ("closed-loop", ["--agents", "0"], "--agents"),
    ("closed-loop", ["--agents", "2.5"], "--agents"),
    ("closed-loop", ["--seed", "-1"], "--seed"),
    ("closed-loop", ["--dt", "-1"], "--dt"),
    ("closed-loop", ["--dt", "nan"], "--dt"),
    ("closed-loop", ["--duration", "nan"], "--duration"),
    ("closed-loop", ["--duration", "inf"], "--duration"),
    ("closed-loop", ["--dt", "5000"], "--duration"),  # the run is shorter than one step
    ("closed-loop", ["--dt", "1e-300", "--duration", "1e300"], "--duration"),
    ("closed-loop", ["--p-detection", "1.5"], "--p-detection"),
    ("closed-loop", ["--p-detection", "-0.1"], "--p-detection"),
    ("closed-loop", ["--p-detection", "nan"], "--p-detection"),
    ("closed-loop", ["--clutter-rate", "-1"], "--clutter-rate"),
    ("closed-loop", ["--clutter-rate", "inf"], "--clutter-rate"),
    ("closed-loop", ["--death-rate", "-1"], "--death-rate"),
    ("closed-loop", ["--birth-rate", "nan"], "--birth-rate"),
    ("closed-loop", ["--death-times", "abc"], "--death-times"),
    ("closed-loop", ["--death-times", "-5"], "--death-times"),
    ("closed-loop", ["--death-times", "0"], "--death-times"),
    ("closed-loop", ["--death-times", "800,nan"], "--death-times"),
    ("closed-loop", ["--death-times", "3000"], "--death-times"),  # after the end (2400 s)
    ("closed-loop", ["--death-times", "3"], "--death-times"),  # before the first step
    ("closed-loop", ["--birth-times", "100,3000"], "--birth-times"),
    ("closed-loop", ["--duration", "600", "--birth-times", "700"], "--birth-times"),
    ("closed-loop", ["--birth-times", "x"], "--birth-times"),
    ("closed-loop", ["--runs", "0"], "--runs"),
    ("closed-loop", ["--runs", "1.5"], "--runs"),
    ("closed-loop", ["--workers", "-1"], "--workers"),
    ("closed-loop", ["--scheduler", ""], "--scheduler"),
    ("closed-loop", ["--control", "lqr"], "--control"),
]


@pytest.mark.parametrize("cmd, flags, flag", BAD, ids=[" ".join([c, *f]) for c, f, _ in BAD])
def test_bad_flag_is_a_usage_error(tmp_path, capsys, cmd, flags, flag):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        main([cmd, "--out", str(out), "--no-plots", *flags])
    assert info.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert lines[0].startswith("usage: rfswarm")
    assert "error:" in lines[-1] and flag in lines[-1], err
    assert "Traceback" not in err
    assert not out.exists()  # refused before any work


@pytest.mark.parametrize(
    "args, flag",
    [
        (["reproduce", "--agents", "0"], "--agents"),
        (["closed-loop", "--p-detection", "1.5"], "--p-detection"),
        (["closed-loop", "--death-times", "abc"], "--death-times"),
    ],
)
def test_bad_flag_in_a_fresh_interpreter(tmp_path, args, flag):
    """The command as a user runs it: exit status 2 and no traceback on stderr."""
    p = subprocess.run(
        [sys.executable, "-m", "rfswarm.cli", *args, "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ),
    )
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("rfswarm ") and "error:" in last and flag in last


def test_output_path_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(SystemExit) as info:
        main(["reproduce", "--out", str(f), "--no-plots", "--agents", "2", "--duration", "30"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--out" in err.strip().splitlines()[-1] and "Traceback" not in err


def test_scheduler_without_dask_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "dask", None)
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    out = tmp_path / "mc"
    args = ["closed-loop", "--out", str(out), "--runs", "2", "--scheduler", "local"]
    with pytest.raises(SystemExit) as info:
        main([*args, "--agents", "3", "--duration", "100", "--no-plots"])
    assert info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--scheduler" in last and "Dask" in last
    assert not out.exists()  # nothing was flown


def test_library_value_error_during_a_run_is_one_line(tmp_path, capsys, monkeypatch):
    """A ValueError raised inside the run comes out as ``rfswarm: error: ...`` (exit status 2);
    any other exception is a bug and keeps its traceback."""
    import rfswarm.pipeline

    def fails(*args, **kwargs):
        raise ValueError("gammas: a bad combination\nfound late")

    monkeypatch.setattr(rfswarm.pipeline, "decentralize", fails)
    args = ["reproduce", "--out", str(tmp_path / "r"), "--agents", "2", "--duration", "30"]
    assert main([*args, "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["rfswarm: error: gammas: a bad combination found late"]

    def bug(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(rfswarm.pipeline, "decentralize", bug)
    with pytest.raises(RuntimeError, match="a bug"):
        main([*args, "--no-plots"])


def test_default_events_after_a_short_run_are_dropped_and_reported(tmp_path, capsys):
    """Given event times past the end are refused (above); the default ones (800 s, 1400 s) are
    dropped from a shorter run, and the log says so."""
    out = tmp_path / "cl"
    args = ["closed-loop", "--out", str(out), "--agents", "3", "--duration", "100"]
    assert main([*args, "--control", "centralized", "--no-plots"]) == 0
    s = strict_loads((out / "summary.json").read_text())
    assert s["config"]["death_times"] == [] and s["config"]["birth_times"] == []
    assert s["events"] == []
    printed = capsys.readouterr().out
    assert "--death-times not given: the default 800 s is after the end" in printed
    assert "--birth-times not given: the default 1400 s is after the end" in printed


# summary.json --------------------------------------------------------------------------------


def test_write_summary_is_strict_json(tmp_path):
    summary = {
        "finite": 1.5,
        "nan": float("nan"),
        "inf": math.inf,
        "series": [1.0, -math.inf, 2.0, float("nan")],
        "nested": {"margin": np.float64(-np.inf), "count": np.int64(3), "ok": np.bool_(True)},
        "matrix": np.array([[1.0, np.nan], [0.0, 2.0]]),
        "pair": (1, 2),
        "cases": [{"loss": np.nan}, None],
        "name": "x",
    }
    path = tmp_path / "summary.json"
    write_summary(path, summary)
    s = strict_loads(path.read_text())
    assert s["finite"] == 1.5
    assert s["nan"] is None and s["nan_note"] == "not finite: nan"
    assert s["inf"] is None and s["inf_note"] == "not finite: inf"
    assert s["series"] == [1.0, None, 2.0, None]
    assert s["series_note"] == "not finite (null here): [1] -inf, [3] nan"
    assert s["nested"] == {
        "margin": None,
        "margin_note": "not finite: -inf",
        "count": 3,
        "ok": True,
    }
    assert s["matrix"] == [[1.0, None], [0.0, 2.0]]
    assert s["matrix_note"] == "not finite (null here): [0][1] nan"
    assert s["pair"] == [1, 2] and "finite_note" not in s and "pair_note" not in s
    assert s["cases"] == [{"loss": None, "loss_note": "not finite: nan"}, None]
    assert s["name"] == "x"
    # the input is not modified
    assert math.isnan(summary["nan"]) and math.isnan(summary["series"][3])


def test_strict_json_lists_many_entries_briefly():
    s = strict_json({"x": [float("nan")] * 25})
    assert s["x"] == [None] * 25
    assert s["x_note"].endswith("(and 15 more)")
    json.dumps(s, allow_nan=False)


def test_strict_json_refuses_what_json_cannot_hold():
    with pytest.raises(TypeError, match="summary"):
        strict_json({"x": object()})


def test_reproduce_summary_is_strict_json(tmp_path):
    """A small end-to-end run: its summary.json parses strictly (unstable gains of the path carry
    NaN metrics, which become null with a note)."""
    out = tmp_path / "r"
    args = ["reproduce", "--out", str(out), "--agents", "3", "--duration", "300", "--no-plots"]
    assert main(args) == 0
    text = (out / "summary.json").read_text()
    s = strict_loads(text)
    assert "NaN" not in text and "Infinity" not in text
    for case in s["path"]:
        for k, v in case.items():
            if v is None:
                assert case[f"{k}_note"].startswith("not finite")
    assert s["settings"]["agents"] == 3


def test_cli_type_functions():
    """The ``type=`` functions accept what they promise."""
    assert cli.positive_int("12") == 12 and cli.nonneg_int("0") == 0
    assert cli.positive_float("1e-3") == 1e-3 and cli.nonneg_float("0") == 0.0
    assert cli.probability("1") == 1.0 and cli.finite_float("-2.5") == -2.5
    assert cli.time_list("800,1600") == (800.0, 1600.0) and cli.time_list("") == ()
    for f, bad in [
        (cli.positive_int, "0"),
        (cli.nonneg_int, "-1"),
        (cli.positive_float, "0"),
        (cli.nonneg_float, "-inf"),
        (cli.finite_float, "nan"),
        (cli.probability, "1.01"),
        (cli.time_list, "1,,x"),
        (cli.scheduler_address, " "),
    ]:
        with pytest.raises(Exception, match="must|expected|times") as info:
            f(bad)
        assert type(info.value).__name__ == "ArgumentTypeError"
