"""Tests of the backend base class lifecycle and the lazy backend registry (hardware)."""

from __future__ import annotations

import gc
import inspect
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import hardware
from hardware import (
    BACKENDS,
    Backend,
    BackendError,
    BackendInitError,
    BackendIOError,
    BackendOption,
    BackendOptionError,
    BackendState,
    BackendStateError,
    BackendTimeoutError,
    Feedback,
    SimulatorControls,
    backend_class,
    create_backend,
)
from hardware.base import json_object

REPO = Path(__file__).resolve().parents[2]


class ToyBackend(Backend):
    """A one-joint backend that records what the base class asks of it."""

    name = "toy"

    def __init__(self, *, fail_open: bool = False) -> None:
        super().__init__()
        self.fail_open = fail_open
        self.calls: list[str] = []
        self.tau_m_Nm = 0.0
        self.read_error: BaseException | None = None
        self.write_error: BaseException | None = None
        self.refuse_resume = False

    def _open(self) -> None:
        self.calls.append("open")
        if self.fail_open:
            raise OSError("no such device")

    def _read(self) -> Feedback:
        self.calls.append("read")
        if self.read_error is not None:
            raise self.read_error
        return Feedback(t_s=0.001, q_rad=0.1, theta_rad=0.2, status=0)

    def _write(self, tau_m_Nm: float) -> None:
        self.calls.append("write")
        if self.write_error is not None:
            raise self.write_error
        self.tau_m_Nm = tau_m_Nm

    def _safe_stop(self) -> None:
        self.calls.append("safe_stop")
        self.tau_m_Nm = 0.0

    def _resume(self) -> None:
        self.calls.append("resume")
        if self.refuse_resume:
            raise RuntimeError("fault still present")

    def _close(self) -> None:
        self.calls.append("close")


def test_lifecycle_open_read_write_close() -> None:
    """test that an opened backend reads and writes, and close() safe-stops and releases it once."""
    b = ToyBackend()
    assert b.state is BackendState.CREATED
    assert b.open() is b
    assert b.state is BackendState.ACTIVE and b.is_active
    fb = b.read()
    assert fb.q_rad == 0.1 and math.isnan(fb.q_true_rad) and math.isnan(fb.theta_true_rad)
    b.write(1.5)
    assert b.tau_m_Nm == 1.5
    b.close()
    b.close()  # second close is a no-op
    assert b.state is BackendState.CLOSED
    assert b.calls == ["open", "read", "write", "safe_stop", "close"]


def test_created_and_closed_backends_refuse_io() -> None:
    """test that read() and write() raise BackendStateError before open() and after close()."""
    b = ToyBackend()
    with pytest.raises(BackendStateError):
        b.read()
    with pytest.raises(BackendStateError):
        b.write(0.0)
    b.safe_stop()  # harmless no-op before open
    b.open()
    b.close()
    for call in (b.read, lambda: b.write(0.0), b.open, b.resume):
        with pytest.raises(BackendStateError):
            call()
    b.safe_stop()
    assert b.calls == ["open", "safe_stop", "close"]


def test_safe_stopped_backend_reads_but_refuses_commands() -> None:
    """test that after safe_stop() state stays readable, torque commands are refused, and resume() re-arms."""
    b = ToyBackend().open()
    b.write(2.0)
    b.safe_stop()
    assert b.state is BackendState.SAFE_STOPPED and b.tau_m_Nm == 0.0
    b.read()
    with pytest.raises(BackendStateError):
        b.write(1.0)
    assert b.tau_m_Nm == 0.0
    b.resume()
    assert b.state is BackendState.ACTIVE
    b.write(1.0)
    assert b.tau_m_Nm == 1.0
    b.close()


def test_io_error_faults_and_safe_stops() -> None:
    """test that an OSError in _write becomes BackendIOError, faults the backend and zeroes the torque."""
    b = ToyBackend().open()
    b.write(3.0)
    b.write_error = OSError("bus off")
    with pytest.raises(BackendIOError) as info:
        b.write(3.0)
    assert isinstance(info.value.__cause__, OSError)
    assert b.state is BackendState.FAULTED and "bus off" in b.fault_reason
    assert b.tau_m_Nm == 0.0 and b.calls[-1] == "safe_stop"
    b.read()  # still readable
    with pytest.raises(BackendStateError):
        b.write(1.0)
    b.write_error = None
    b.refuse_resume = True
    with pytest.raises(BackendStateError, match="fault still present"):
        b.resume()
    assert b.state is BackendState.FAULTED
    b.refuse_resume = False
    b.resume()
    assert b.state is BackendState.ACTIVE and b.fault_reason == ""
    b.close()


def test_timeout_keeps_state() -> None:
    """test that a TimeoutError from _read becomes BackendTimeoutError and leaves the backend ACTIVE."""
    b = ToyBackend().open()
    b.read_error = TimeoutError("no feedback frame")
    with pytest.raises(BackendTimeoutError) as info:
        b.read()
    assert isinstance(info.value, TimeoutError)
    assert b.state is BackendState.ACTIVE
    b.close()


def test_bug_in_backend_faults_and_propagates() -> None:
    """test that an unexpected exception in a hook faults the backend and propagates unchanged."""
    b = ToyBackend().open()
    b.read_error = ZeroDivisionError("oops")
    with pytest.raises(ZeroDivisionError):
        b.read()
    assert b.state is BackendState.FAULTED
    b.close()


def test_non_finite_torque_refused() -> None:
    """test that NaN or infinite torque commands raise ValueError and are never sent."""
    b = ToyBackend().open()
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError):
            b.write(bad)
    assert "write" not in b.calls and b.state is BackendState.ACTIVE
    b.close()


def test_failed_open_raises_init_error_and_cleans_up() -> None:
    """test that a failing _open raises BackendInitError, calls _close, and leaves the backend CLOSED."""
    b = ToyBackend(fail_open=True)
    with pytest.raises(BackendInitError, match="no such device"):
        b.open()
    assert b.state is BackendState.CLOSED
    assert b.calls == ["open", "close"]


def test_context_manager_opens_and_closes() -> None:
    """test that `with backend:` opens a CREATED backend and closes it on exit, also on error."""
    b = ToyBackend()
    with pytest.raises(RuntimeError):
        with b as active:
            assert active.state is BackendState.ACTIVE
            raise RuntimeError("experiment failed")
    assert b.state is BackendState.CLOSED and b.calls[-2:] == ["safe_stop", "close"]


def test_unclosed_backend_warns_when_collected() -> None:
    """test that garbage-collecting an open backend emits ResourceWarning and closes it."""
    calls: list[str] = []
    b = ToyBackend().open()
    b.calls = calls
    with pytest.warns(ResourceWarning, match="not closed"):
        del b
        gc.collect()
    assert calls == ["safe_stop", "close"]


def test_exception_tree() -> None:
    """test that every backend error derives from BackendError and timeouts are TimeoutErrors."""
    for exc in (BackendInitError, BackendIOError, BackendTimeoutError, BackendStateError):
        assert issubclass(exc, BackendError)
    assert issubclass(BackendTimeoutError, TimeoutError)


def test_subclass_must_implement_hooks() -> None:
    """test that a backend missing a hook cannot be instantiated."""

    class Incomplete(Backend):
        def _open(self) -> None: ...

    with pytest.raises(TypeError):
        Incomplete()  # type: ignore[abstract]


# ---------------------------------------------------------------------- registry


def test_unknown_backend_lists_known_names() -> None:
    """test that create_backend with an unknown name raises BackendInitError naming the known backends."""
    with pytest.raises(BackendInitError) as info:
        create_backend("warp-drive")
    for known in ("sim", "can", "can-emulated"):
        assert known in str(info.value)


def test_registry_imports_lazily(monkeypatch: pytest.MonkeyPatch) -> None:
    """test that create_backend imports the registered module on demand and passes kwargs."""
    monkeypatch.setitem(BACKENDS, "toy", (__name__, "ToyBackend"))
    b = create_backend("toy", fail_open=True)
    assert isinstance(b, ToyBackend) and b.fail_open and b.state is BackendState.CREATED
    monkeypatch.setitem(BACKENDS, "missing", ("hardware.no_such_module", "X"))
    with pytest.raises(BackendInitError, match="cannot import"):
        create_backend("missing")
    monkeypatch.setitem(BACKENDS, "not-a-backend", (__name__, "REPO"))
    with pytest.raises(BackendInitError, match="not a Backend"):
        create_backend("not-a-backend")


def test_importing_hardware_does_not_import_can() -> None:
    """test that importing hardware (and the sim backend, if present) never imports python-can."""
    code = textwrap.dedent(
        """
        import importlib.util, sys
        import hardware
        if importlib.util.find_spec("hardware.sim") is not None:
            hardware.backend_class("sim")
        print("can" in sys.modules)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert out.stdout.strip() == "False"
    assert set(hardware.BACKENDS) >= {"sim", "can", "can-emulated"}


# ---------------------------------------------------------------------- options and simulator controls


def _constructor_default(cls: type[Backend], name: str) -> object:
    """The default of keyword ``name`` in the first ``__init__`` of ``cls``'s MRO that takes it."""
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is not None and name in inspect.signature(init).parameters:
            return inspect.signature(init).parameters[name].default
    raise AssertionError(f"{cls.__name__} takes no keyword {name!r}")


@pytest.mark.parametrize("name", sorted(BACKENDS))
def test_every_backend_declares_well_formed_options(name: str) -> None:
    """test that each registered backend declares its options as data whose names are
    constructor keywords with the declared default, whose flags are unique, and whose
    defaults are among their choices and parse as their type"""
    cls = backend_class(name)
    options = cls.options
    assert options, f"{name} declares no options"
    assert all(isinstance(o, BackendOption) for o in options)
    flags = [o.flag for o in options]
    assert len(set(flags)) == len(flags) and all(f.startswith("--") for f in flags), flags
    assert len({o.name for o in options}) == len(options)
    for o in options:
        assert o.help and o.type in (str, int, float, bool) or callable(o.type), o
        assert _constructor_default(cls, o.name) == o.default, (name, o.name)
        if o.choices is not None:
            assert o.default in o.choices, o
        if o.default is not None:
            assert o.parse(o.default) == o.default, o


def test_backend_option_parses_text_and_json_values_naming_its_flag() -> None:
    """test that BackendOption.parse turns command-line text into its type, passes JSON values
    of the right type, and refuses a bad value or choice with a BackendOptionError naming the flag"""
    n = BackendOption("node_id", int, "node", default=1, flag="--can-node-id")
    assert n.parse("3") == 3 and n.parse(4) == 4 and n.parse(5.0) == 5
    f = BackendOption("delay_s", float, "delay, s", default=0.5)
    assert f.flag == "--delay-s" and f.parse("2.5e-3") == 2.5e-3 and f.parse(2) == 2.0
    b = BackendOption("timing", bool, "timing", default=True)
    assert b.parse("off") is False and b.parse("Yes") is True and b.parse(False) is False
    c = BackendOption("latch", str, "latch", default="end", choices=("end", "receive"))
    assert c.parse("receive") == "receive"
    j = BackendOption("environment", json_object, "env")
    assert j.parse('{"type": "wall"}') == {"type": "wall"}
    for opt, bad, needle in ((n, "x", "invalid int value 'x'"), (n, 2.5, "expected int"), (n, True, "expected int"),
                             (f, "nan", "must be finite"), (f, "fast", "invalid float value"),
                             (b, "maybe", "expected true or false"), (b, 3, "expected bool"),
                             (c, "sometimes", "must be one of end, receive"), (j, "[1]", "a JSON object is needed"),
                             (j, "{", "not valid JSON")):
        with pytest.raises(BackendOptionError) as info:
            opt.parse(bad)
        assert str(info.value).startswith(opt.flag + ": ") and needle in str(info.value), str(info.value)
        assert info.value.option == opt.flag and isinstance(info.value, ValueError)
    with pytest.raises(ValueError, match="must start with '--'"):
        BackendOption("x", str, "x", flag="-x")


class OptionsBackend(ToyBackend):
    """A toy backend with declared options and a constructor that checks one of them."""

    name = "toy-options"
    options = (BackendOption("gain", float, "a gain", default=1.0, flag="--toy-gain"),
               BackendOption("label", str, "a label", default="a"))

    def __init__(self, *, gain: float = 1.0, label: str = "a", tick_rate_hz: float = 2000.0,
                 fail_open: bool = False) -> None:
        super().__init__(fail_open=fail_open)
        if gain < 0:
            raise ValueError(f"gain must be >= 0, got {gain}")
        if label == "never":
            raise ValueError("not today")
        self.gain, self.label, self.tick_rate_hz = gain, label, tick_rate_hz


def test_from_options_builds_the_backend_and_refuses_naming_the_option() -> None:
    """test that Backend.from_options parses declared options, passes other constructor keywords,
    sets the tick rate, and refuses an unknown name, a bad value or a value the constructor
    refuses with a BackendOptionError naming the option (nothing built)"""
    b = OptionsBackend.from_options({"gain": "2.5", "label": "x", "fail_open": True}, tick_rate_hz=500.0)
    assert (b.gain, b.label, b.fail_open, b.tick_rate_hz, b.state) == (2.5, "x", True, 500.0, BackendState.CREATED)
    assert OptionsBackend.from_options(None, tick_rate_hz=1000.0).gain == 1.0
    cases = [({"gian": 1}, "gian", "has no option 'gian'"), ({"gain": "high"}, "--toy-gain", "invalid float"),
             ({"gain": -1.0}, "--toy-gain", "--toy-gain: gain must be >= 0"),
             ({"tick_rate_hz": 10}, "tick_rate_hz", "the loop's tick rate"),
             ({"label": "never"}, None, "the toy-options backend refused its options: not today")]
    for opts, option, needle in cases:
        with pytest.raises(BackendOptionError) as info:
            OptionsBackend.from_options(opts, tick_rate_hz=2000.0)
        assert info.value.option == option and needle in str(info.value), str(info.value)


def test_simulator_controls_are_an_explicit_interface() -> None:
    """test that a plain backend has no simulator controls (simulator() is None), that the
    simulator and the emulated device implement SimulatorControls, and that an incomplete
    implementation cannot be instantiated"""
    assert ToyBackend().simulator() is None
    sim = backend_class("sim")(tick_rate_hz=1000.0)
    assert sim.simulator() is sim and isinstance(sim, SimulatorControls)
    from hardware.emulated_device import EmulatedSeaDevice

    assert issubclass(EmulatedSeaDevice, SimulatorControls)
    assert SimulatorControls.__abstractmethods__ >= {"set_environment", "inject", "clear_disturbances", "reset_state",
                                                    "set_human_hold", "set_weight", "make_plant", "set_plant",
                                                    "describe", "plant_params"}

    class Half(SimulatorControls):
        def set_environment(self, env):  # the rest is missing
            pass

    with pytest.raises(TypeError, match="abstract"):
        Half()  # type: ignore[abstract]
