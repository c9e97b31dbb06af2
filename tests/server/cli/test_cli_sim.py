"""The ``sealab sim`` / ``sweep`` command line, run as a real subprocess and compared with the
simulator run in this process (the same code on the same inputs gives the same numbers)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from control_core.params import ParameterError
from control_core.scenario import (
    PRESETS,
    Scenario,
    apply_settings,
    get_preset,
    simulate,
)
from server.cli import main as cli_main
from server.protocol.strict_json import json_safe
from tests.image_checks import (
    axes_boxes,
    check_figure,
    read_png,
    shaded_columns,
    shaded_fraction,
    trace_mask,
)

SEALAB = [sys.executable, "-m", "server.cli"]


@dataclass(repr=False)
class Run:
    """A finished ``sealab`` subprocess; ``str()`` shows the command and its output."""

    args: list[str]
    returncode: int
    stdout: str
    stderr: str

    def __str__(self) -> str:
        return (f"sealab {' '.join(self.args)} exited {self.returncode}\n--- stdout ---\n{self.stdout[-4000:]}"
                f"\n--- stderr ---\n{self.stderr[-4000:]}")

    __repr__ = __str__  # pytest shows an assertion message object by its repr


def run(tmp_path: Path, *args: str, timeout: float = 120) -> Run:
    """Run ``sealab ARGS`` in ``tmp_path`` with stdout/stderr to files there; return both."""
    logs = tmp_path / "logs"
    logs.mkdir(exist_ok=True)
    n = len(list(logs.iterdir())) // 2
    out_p, err_p = logs / f"{n}-{args[0]}.out", logs / f"{n}-{args[0]}.err"
    with open(out_p, "wb") as out, open(err_p, "wb") as err:
        proc = subprocess.run([*SEALAB, *args], stdout=out, stderr=err, cwd=tmp_path, timeout=timeout, check=False,
                              env=dict(os.environ, SEALAB_RECORDINGS=str(tmp_path / "recordings")))
    return Run(list(args), proc.returncode, out_p.read_text(), err_p.read_text())


def _scenario(preset: str, settings: dict[str, str], duration_s: float | None) -> Scenario:
    """The scenario ``sealab sim PRESET --set ... --duration D`` runs (as cmd_sim builds it)."""
    scn = apply_settings(get_preset(preset), settings)
    return apply_settings(scn, {"duration_s": duration_s}) if duration_s is not None else scn


def _assert_same_metrics(got: dict[str, Any], want: dict[str, float], what: str) -> None:
    """JSON metrics (NaN printed as null) equal the in-process ones."""
    assert set(got) == set(want), (what, sorted(got), sorted(want))
    for k, w in want.items():
        if math.isnan(w):
            assert got[k] is None, (what, k, got[k])
        else:
            assert got[k] == pytest.approx(w, rel=1e-12, abs=1e-15), (what, k, got[k], w)


def test_list_prints_one_line_per_preset(tmp_path: Path) -> None:
    """test that `sealab sim --list` prints the nine presets, one per line, with mode and description"""
    out = run(tmp_path, "sim", "--list")
    assert out.returncode == 0, str(out)
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert [ln.split()[0] for ln in lines] == list(PRESETS), str(out)
    for ln, scn in zip(lines, PRESETS.values()):
        assert ln.split(None, 2)[1:] == [scn.mode, scn.description], ln


@pytest.mark.slow
def test_sim_json_equals_the_simulator(tmp_path: Path) -> None:
    """test that `sealab sim PRESET --json` prints the preset, its parameters and the metrics the
    simulator computes for the same settings, step metrics included for a step"""
    out = run(tmp_path, "sim", "fig4b", "--duration", "3", "--set", "rho=0.03", "--json")
    assert out.returncode == 0, str(out)
    obj = json.loads(out.stdout)
    scn = _scenario("fig4b", {"rho": "0.03"}, 3.0)
    want = simulate(scn).metrics()
    assert obj["preset"] == "fig4b"
    assert obj["params"] == json_safe(scn.params())
    assert obj["params"]["controller.position.rho_Nm"] == 0.03 and obj["params"]["duration_s"] == 3.0
    _assert_same_metrics(obj["metrics"], want, "fig4b")
    m = obj["metrics"]
    # and the numbers are those of a tracking run: mrad errors, torque within the limit; the
    # 3 s run ends before the disturbance window (9–14 s): no window metric, all of it quiet
    assert 1e-4 < m["rms_error"] < m["max_error"] < 0.05
    assert m["rms_error_window"] is None and m["rms_error_quiet"] == m["rms_error"]
    assert 0.5 < m["peak_torque"] < 8.0 and m["saturated_fraction"] == 0.0
    assert m["hf_torque_rms"] > 0 and m["torque_tv"] > 0
    step_out = run(tmp_path, "sim", "fig4c", "--duration", "4", "--json")
    assert step_out.returncode == 0, str(step_out)
    step = json.loads(step_out.stdout)["metrics"]
    _assert_same_metrics(step, simulate(_scenario("fig4c", {}, 4.0)).metrics(), "fig4c")
    assert 0.0 <= step["overshoot"] < 0.05  # the 0.1592 rad step: no overshoot (README)
    assert 0.0 < step["rise_time"] < step["settling_time"] < 3.0


def test_sim_text_prints_claim_speed_and_metrics(tmp_path: Path) -> None:
    """test that `sealab sim PRESET` prints the description, the paper's claim, the speed and
    every metric with its unit, at the simulator's values"""
    out = run(tmp_path, "sim", "fig6b", "--duration", "2")
    assert out.returncode == 0, str(out)
    scn = _scenario("fig6b", {}, 2.0)
    want = simulate(scn).metrics()
    lines = out.stdout.splitlines()
    assert lines[0] == f"{scn.name}: {scn.description}"
    assert lines[1] == f"paper's claim: {scn.claim}"
    assert lines[2].startswith("simulated 2 s in ") and "x real time" in lines[2]
    shown = {ln.split()[0]: ln.split()[1:] for ln in lines[3:]}
    assert set(shown) == set(want), str(out)
    for k, w in want.items():
        value = shown[k][0]
        if math.isnan(w):
            assert value == "-", (k, value)
        else:
            assert float(value) == pytest.approx(w, rel=1e-3), (k, value, w)  # 4 significant digits
    assert shown["rms_error"][1] == "N·m" and shown["torque_tv"][1] == "N·m/s"


@pytest.mark.slow
def test_sim_plot_draws_the_four_panels(tmp_path: Path) -> None:
    """test that --plot draws the four-panel figure: reference and response, error, motor
    torque and the estimate, each trace across the whole run, under a title"""
    path = tmp_path / "fig.png"
    out = run(tmp_path, "sim", "fig6a", "--duration", "2", "--plot", str(path))
    assert out.returncode == 0, str(out)
    assert f"figure: {path}" in out.stdout and "rms_error" in out.stdout
    info = check_figure(path, panels=[["C0", "k"], ["C3"], ["C2"], ["C4"]])
    assert info["colours"] == ["C0", "C2", "C3", "C4"], info  # one colour per trace, no others


@pytest.mark.slow
def test_sim_plot_shades_the_disturbance_window(tmp_path: Path) -> None:
    """test that the figure of a position run shades its disturbance window at the right times
    (4–5.5 s of a 6 s run) in every panel, with both estimates drawn"""
    path = tmp_path / "fig4c.png"
    out = run(tmp_path, "sim", "fig4c", "--duration", "6", "--set", "disturbances.0.t0_s=4",
              "--set", "disturbances.0.t1_s=5.5", "--plot", str(path))
    assert out.returncode == 0, str(out)
    check_figure(path, panels=[["C0", "k"], ["C3"], ["C2"], ["C4", "C5"]])
    img = read_png(path)
    boxes = axes_boxes(img)
    # the panels share the time axis; the motor torque (no legend over it) spans t = 0 … 6 s
    trace = trace_mask(boxes[2].inner(img), "C2").any(axis=0).nonzero()[0]
    t0_px, t1_px = trace.min(), trace.max()

    def frac(px: float) -> float:
        return (px - t0_px) / (t1_px - t0_px) * 6.0

    for k, box in enumerate(boxes):
        region = box.inner(img)
        cols = shaded_columns(region).nonzero()[0]
        assert cols.size, f"panel {k}: no shaded window"
        assert frac(cols.min()) == pytest.approx(4.0, abs=0.1), (k, frac(cols.min()))
        assert frac(cols.max()) == pytest.approx(5.5, abs=0.1), (k, frac(cols.max()))
        assert shaded_fraction(region) == pytest.approx((cols.max() - cols.min() + 1) / region.shape[1], abs=0.01)


@pytest.mark.slow
def test_sim_plot_of_a_run_ending_before_the_window_keeps_its_time_axis(tmp_path: Path) -> None:
    """test that a 2 s fig4c run (window at 13–19 s) is drawn over its own 2 s, unshaded"""
    path = tmp_path / "short.png"
    out = run(tmp_path, "sim", "fig4c", "--duration", "2", "--plot", str(path))
    assert out.returncode == 0, str(out)
    # the reference (k) is hidden under the link angle (C0) until the step at 1 s
    check_figure(path, panels=[["C0", ("k", 0.4)], ["C3"], ["C2"], ["C4", "C5"]])
    img = read_png(path)
    assert all(shaded_fraction(b.inner(img)) == 0.0 for b in axes_boxes(img))


def test_bad_settings_are_refused_with_a_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """test that an unknown preset, parameter or bad value exits 2 with a clear message and
    runs nothing (one case through the real command, the others through server.cli.main)"""
    out = run(tmp_path, "sim", "fig4b", "--set", "rho=abc")
    assert out.returncode == 2 and out.stdout == "", str(out)
    assert out.stderr == "sealab sim: rho_Nm must be a number, got 'abc'\n", str(out)
    for args, needle in ((["sim", "fig9z"], "unknown preset"), (["sim", "fig4b", "--set", "nope=1"], "unknown setting"),
                         (["sim", "fig4b", "--set", "rho=-1"], ">= 0"),
                         (["sim", "fig4b", "--set", "rho"], "expects name=value"),
                         (["sweep", "fig4b", "--set", "g_smc=100,abc"], "must be a number"),
                         (["sweep", "fig4b", "--set", "g_smc="], "needs at least one value"),
                         (["sweep", "fig4b"], "at least one --set")):
        assert cli_main(args) == 2, args
        got = capsys.readouterr()
        assert got.err.startswith(f"sealab {args[0]}: ") and needle in got.err, (args, got.err)
        assert got.out == "", (args, got.out)  # nothing ran


@pytest.mark.slow
def test_sweep_runs_every_combination_with_progress(tmp_path: Path) -> None:
    """test that a sweep runs the product of the values, each run's metrics those of the
    simulator for its settings, shows progress, and prints them as a table"""
    out = run(tmp_path, "sweep", "fig4b", "--set", "g_smc=150,250", "--set", "rho=0.01,0.04", "--duration", "1.5",
              "--json", "--jobs", "2")
    assert out.returncode == 0, str(out)
    obj = json.loads(out.stdout)
    assert obj["preset"] == "fig4b" and obj["grid"] == {"g_smc": ["150", "250"], "rho": ["0.01", "0.04"]}
    combos = [(r["settings"]["g_smc"], r["settings"]["rho"]) for r in obj["runs"]]
    assert combos == [("150", "0.01"), ("150", "0.04"), ("250", "0.01"), ("250", "0.04")]
    for r in obj["runs"]:
        want = simulate(apply_settings(get_preset("fig4b"), r["settings"]), duration_s=1.5).metrics()
        _assert_same_metrics(r["metrics"], want, str(r["settings"]))
    assert obj["wall_s"] > 0
    assert "4/4" in out.stderr and "0/4" in out.stderr, str(out)
    table = run(tmp_path, "sweep", "fig4b", "--set", "rho=0.01,0.04", "--duration", "1.5")
    assert table.returncode == 0, str(table)
    lines = table.stdout.splitlines()
    header = lines[0].split()
    assert header[0] == "rho" and "rms_error" in header and "overshoot" not in header  # NaN columns left out
    assert set(lines[1]) <= {"-", " "}
    rows = [dict(zip(header, ln.split())) for ln in lines[2:4]]
    for row in rows:
        want = simulate(apply_settings(get_preset("fig4b"), {"rho": row["rho"]}), duration_s=1.5).metrics()
        assert float(row["rms_error"]) == pytest.approx(want["rms_error"], rel=1e-3), row
    assert lines[4].startswith("2 runs of fig4b in ")


def test_apply_settings_is_all_or_nothing() -> None:
    """test that one bad setting leaves the scenario unchanged (nothing half-applied)"""
    base = PRESETS["fig4b"]
    with pytest.raises(ParameterError):
        apply_settings(base, {"rho": 0.05, "g_smc": "nan"})
    assert base.controller.position.rho_Nm == 0.02
    ok = apply_settings(base, {"rho": 0.05, "plant.weight_kg": 0})
    assert ok.controller.position.rho_Nm == 0.05 and ok.plant.weight_kg == 0.0


@pytest.mark.parametrize("settings", [{"g_smc": 0}, {"g_dob": -5}, {"switching": "tanh"}, {"link_filter_sections": 2.5},
                                      {"substeps": 0}, {"reference.amplitude": "inf"}, {"duration_s": -1}])
def test_invalid_values_raise_parameter_error(settings: dict[str, Any]) -> None:
    """test that out-of-range or ill-typed values raise ParameterError"""
    with pytest.raises(ParameterError):
        apply_settings(PRESETS["fig4b"], settings)
