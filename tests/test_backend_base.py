"""Tests of the backend base class lifecycle and the lazy backend registry (hardware)."""

from __future__ import annotations

import gc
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
    BackendState,
    BackendStateError,
    BackendTimeoutError,
    Feedback,
    create_backend,
)

REPO = Path(__file__).resolve().parents[1]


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
