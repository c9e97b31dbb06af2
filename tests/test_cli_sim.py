"""The ``sealab sim`` / ``sweep`` command line, run as a real subprocess."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from control_core.params import ParameterError
from control_core.scenario import PRESETS, apply_settings

SEALAB = [sys.executable, "-m", "server.cli"]


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*SEALAB, *args], capture_output=True, text=True, timeout=timeout)


def test_list_prints_one_line_per_preset():
    """test that `sealab sim --list` prints the nine presets, one per line"""
    out = run("sim", "--list")
    assert out.returncode == 0
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert [ln.split()[0] for ln in lines] == list(PRESETS)


def test_sim_json_has_the_documented_shape():
    """test that `sealab sim PRESET --json` prints one object with preset, params and the named metrics"""
    out = run("sim", "fig4b", "--duration", "3", "--set", "rho=0.03", "--json")
    assert out.returncode == 0, out.stderr
    obj = json.loads(out.stdout)
    assert obj["preset"] == "fig4b"
    assert obj["params"]["controller.position.rho_Nm"] == 0.03
    assert obj["params"]["duration_s"] == 3.0
    for k in ("rms_error", "max_error", "rms_error_window", "rms_error_quiet", "hf_torque_rms", "torque_tv",
              "peak_torque", "saturated_fraction"):
        assert k in obj["metrics"]
    assert 0 < obj["metrics"]["rms_error"] < 0.05
    step = json.loads(run("sim", "fig4c", "--duration", "4", "--json").stdout)
    for k in ("overshoot", "rise_time", "settling_time"):
        assert k in step["metrics"]


def test_sim_plot_writes_a_png(tmp_path):
    """test that --plot draws a PNG figure"""
    path = tmp_path / "fig.png"
    out = run("sim", "fig6a", "--duration", "2", "--plot", str(path))
    assert out.returncode == 0, out.stderr
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert "rms_error" in out.stdout


def test_bad_settings_are_refused_with_a_message():
    """test that an unknown preset, parameter or bad value exits 2 with a clear message"""
    for args, needle in ((["sim", "fig9z"], "unknown preset"), (["sim", "fig4b", "--set", "nope=1"], "unknown setting"),
                         (["sim", "fig4b", "--set", "rho=abc"], "must be a number"),
                         (["sim", "fig4b", "--set", "rho=-1"], ">= 0"),
                         (["sweep", "fig4b", "--set", "g_smc=100,abc"], "must be a number")):
        out = run(*args)
        assert out.returncode == 2, (args, out.stdout)
        assert needle in out.stderr, (args, out.stderr)


def test_sweep_runs_every_combination_with_progress():
    """test that a sweep runs the product of the values, prints a table and shows progress"""
    out = run("sweep", "fig4b", "--set", "g_smc=150,250", "--set", "rho=0.01,0.04", "--duration", "1.5", "--json")
    assert out.returncode == 0, out.stderr
    obj = json.loads(out.stdout)
    combos = [(r["settings"]["g_smc"], r["settings"]["rho"]) for r in obj["runs"]]
    assert sorted(combos) == sorted([("150", "0.01"), ("150", "0.04"), ("250", "0.01"), ("250", "0.04")])
    assert all(r["metrics"]["rms_error"] is not None for r in obj["runs"])
    assert "4/4" in out.stderr
    table = run("sweep", "fig4b", "--set", "rho=0.01,0.04", "--duration", "1.5")
    assert "rms_error" in table.stdout and table.stdout.count("\n") >= 4


def test_apply_settings_is_all_or_nothing():
    """test that one bad setting leaves the scenario unchanged (nothing half-applied)"""
    base = PRESETS["fig4b"]
    with pytest.raises(ParameterError):
        apply_settings(base, {"rho": 0.05, "g_smc": "nan"})
    assert base.controller.position.rho_Nm == 0.02
    ok = apply_settings(base, {"rho": 0.05, "plant.weight_kg": 0})
    assert ok.controller.position.rho_Nm == 0.05 and ok.plant.weight_kg == 0.0


@pytest.mark.parametrize("settings", [{"g_smc": 0}, {"g_dob": -5}, {"switching": "tanh"}, {"link_filter_sections": 2.5},
                                      {"substeps": 0}, {"reference.amplitude": "inf"}, {"duration_s": -1}])
def test_invalid_values_raise_parameter_error(settings):
    """test that out-of-range or ill-typed values raise ParameterError"""
    with pytest.raises(ParameterError):
        apply_settings(PRESETS["fig4b"], settings)
