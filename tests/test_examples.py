"""The examples run (a tutorial that is also a test)."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_star_formation_example(tmp_path):
    out = tmp_path / "star.png"
    res = _load("star_formation").main(["--agents", "4", "--duration", "900", "--out", str(out)])
    assert res["converged"]
    assert res["ospa"] < 0.2
    assert out.stat().st_size > 10_000


def test_star_formation_example_with_thrust_bound(tmp_path):
    out = tmp_path / "star_bounded.png"
    res = _load("star_formation").main(
        ["--agents", "4", "--duration", "900", "--u-max", "2e-4", "--out", str(out)]
    )
    assert res["max_u"] <= 2e-4 * (1 + 1e-12)
    assert res["ospa"] < 0.2
