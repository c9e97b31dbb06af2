"""The backend interface: one small base class every actuator backend implements.

Lifecycle (the base class enforces it; subclasses never check states)::

    CREATED --open()--> ACTIVE --safe_stop()--> SAFE_STOPPED --resume()--> ACTIVE
                          |  read/write fail (BackendIOError or a bug)       ^
                          +---------------------------------> FAULTED -resume()-+
    any state --close()--> CLOSED        (close() of a CLOSED backend does nothing)

================  ========  ========  ===========  ============  ==========
state             read()    write()   safe_stop()  resume()      close()
================  ========  ========  ===========  ============  ==========
CREATED           refused   refused   no-op        refused       -> CLOSED
ACTIVE            yes       yes       -> SAFE_ST.  refused       -> CLOSED
SAFE_STOPPED      yes       refused   no-op*       -> ACTIVE     -> CLOSED
FAULTED           yes       refused   yes, stays   -> ACTIVE     -> CLOSED
CLOSED            refused   refused   no-op        refused       no-op
================  ========  ========  ===========  ============  ==========

(*) ``_safe_stop`` is called again, which must be harmless. "refused" raises
:class:`~hardware.errors.BackendStateError`. ``with backend:`` opens a CREATED backend and
closes it on exit; ``close()`` safe-stops an open backend before releasing it. A backend
garbage-collected while open emits a ``ResourceWarning`` and is closed.

Subclass contract (write only these; call ``super().__init__()`` from ``__init__``)::

    class SimBackend(Backend):
        name = "sim"
        def _open(self) -> None: ...            # acquire resources; raise on failure
        def _read(self) -> Feedback: ...        # newest feedback, never blocks > 1 tick
        def _write(self, tau_m_Nm: float) -> None: ...   # finite, link-side N·m
        def _safe_stop(self) -> None: ...       # zero torque; idempotent
        def _close(self) -> None: ...           # release; tolerate a partial _open
        def _resume(self) -> None: ...          # optional: re-arm after a safe stop/fault

Options (what a user may set from the command line) are data, declared by each backend
class in :attr:`Backend.options` as :class:`BackendOption` items (name, type, default, help,
choices); :meth:`Backend.from_options` builds the backend from their values.  The command line
(``server/cli``) turns every registered backend's options into arguments; this package never
parses arguments itself.

A simulated actuator also has the controls of :class:`SimulatorControls` (environment,
disturbances, weight, the human's hand, reset); :meth:`Backend.simulator` returns them, or
``None`` for real hardware.

Errors inside the hooks: raise :class:`~hardware.errors.BackendIOError` for a failed
transfer (the base marks the backend FAULTED and safe-stops it),
:class:`~hardware.errors.BackendTimeoutError` for a missing answer (state unchanged), and
anything from ``_open`` becomes :class:`~hardware.errors.BackendInitError`. ``OSError`` and
``TimeoutError`` from the hooks are wrapped into the matching backend error; any other
exception faults the backend and propagates unchanged. Call a backend from one thread (the
control loop's).
"""

from __future__ import annotations

import abc
import enum
import inspect
import json
import math
import re
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from hardware.errors import (
    BackendError,
    BackendInitError,
    BackendIOError,
    BackendOptionError,
    BackendStateError,
    BackendTimeoutError,
)

if TYPE_CHECKING:
    from control_core.disturbances import Disturbance
    from control_core.params import PlantParams
    from control_core.plant import Environment, Plant

__all__ = ["Backend", "BackendOption", "BackendState", "Feedback", "SimulatorControls", "Status", "json_object"]


class BackendState(enum.Enum):
    """Lifecycle state of a :class:`Backend`."""

    CREATED = "created"
    ACTIVE = "active"
    SAFE_STOPPED = "safe_stopped"
    FAULTED = "faulted"
    CLOSED = "closed"


class Status(enum.IntFlag):
    """Common bits of :attr:`Feedback.status`; bits 16..31 are free for backend-specific flags."""

    OK = 0
    FAULT = 1 << 0  # driver reports a fault
    TORQUE_LIMITED = 1 << 1  # last command was saturated
    ENCODER_ERROR = 1 << 2  # an encoder reading is invalid
    COMM_TIMEOUT = 1 << 3  # feedback is stale (no fresh frame)
    WATCHDOG = 1 << 4  # driver watchdog expired and zeroed the torque
    ESTOP = 1 << 5  # emergency stop engaged


@dataclass(slots=True)
class Feedback:
    """One sample of actuator feedback."""

    t_s: float
    """Backend time of the sample, s."""
    q_rad: float
    """Link encoder angle, rad."""
    theta_rad: float
    """Motor angle referred to the link side (after the gear ratio), rad."""
    q_true_rad: float = math.nan
    """True link angle, rad (simulator only; NaN if unknown)."""
    theta_true_rad: float = math.nan
    """True motor angle referred to the link side, rad (simulator only; NaN if unknown)."""
    status: int = 0
    """Bitmask of :class:`Status` flags (and backend-specific bits 16..31)."""
    tau_s_true_Nm: float = math.nan
    """True spring torque, N·m (simulator only)."""
    tau_dis_Nm: float = math.nan
    """Injected external torque on the link, N·m (simulator only)."""
    tau_env_Nm: float = math.nan
    """Torque of the environment (wall, human) on the link, N·m (simulator only)."""


def json_object(text: str) -> dict[str, Any]:
    """A :attr:`BackendOption.type` for a JSON object given as text (``'{"type": "wall"}'``)."""
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"not valid JSON: {exc}") from None
    if not isinstance(value, dict):
        raise ValueError(f"a JSON object is needed, got {type(value).__name__}")
    return value


_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


@dataclass(frozen=True, slots=True)
class BackendOption:
    """One option a backend takes from the command line, as data (the CLI makes it an argument).

    ``type`` parses the command-line text: ``str``, ``int``, ``float``, ``bool`` (a switch with
    a ``--no-`` form), or a function of one string that raises ``ValueError`` (e.g.
    :func:`json_object`).  ``default`` is the constructor's default (shown in the help); an
    option not given is not passed, so the constructor's own default applies.  Backends that
    declare the same ``flag`` share one argument (its ``type`` must be the same).
    """

    name: str
    """The constructor keyword (``node_id``)."""
    type: Callable[[str], Any]
    help: str
    """One line, with units."""
    default: Any = None
    choices: tuple[Any, ...] | None = None
    flag: str = ""
    """The command-line flag; default ``--`` + name with ``_`` → ``-`` (``--node-id``)."""
    metavar: str | None = None

    def __post_init__(self) -> None:
        if not self.flag:
            object.__setattr__(self, "flag", "--" + self.name.replace("_", "-"))
        if not self.flag.startswith("--"):
            raise ValueError(f"option {self.name!r}: flag must start with '--', got {self.flag!r}")

    @property
    def type_name(self) -> str:
        """``int``, ``float``, ... or the parser function's name."""
        return getattr(self.type, "__name__", str(self.type))

    def parse(self, value: Any) -> Any:
        """The option's value from command-line text, or from a JSON value (``--backend-options``).

        Raises:
            BackendOptionError: the value does not parse or is not among the choices; the
                message names :attr:`flag`.
        """
        t = self.type
        if isinstance(value, str) and t is not str:
            text = value.strip()
            if t is bool:
                if text.lower() not in _TRUE + _FALSE:
                    raise BackendOptionError(f"{self.flag}: expected true or false, got {value!r}", option=self.flag)
                value = text.lower() in _TRUE
            else:
                try:
                    value = t(text)
                except (ValueError, TypeError) as exc:
                    detail = f" ({exc})" if t not in (int, float) else ""
                    raise BackendOptionError(f"{self.flag}: invalid {self.type_name} value {value!r}{detail}",
                                             option=self.flag) from None
        if t in (int, float, bool):
            ok = isinstance(value, bool) if t is bool else (
                isinstance(value, (int, float)) and not isinstance(value, bool))
            if t is int and ok and isinstance(value, float):
                ok = value.is_integer()
            if not ok:
                raise BackendOptionError(f"{self.flag}: expected {self.type_name}, got {value!r}", option=self.flag)
            value = t(value)
            if t is float and not math.isfinite(value):
                raise BackendOptionError(f"{self.flag}: must be finite, got {value!r}", option=self.flag)
        if self.choices is not None and value not in self.choices:
            allowed = ", ".join(map(str, self.choices))
            raise BackendOptionError(f"{self.flag}: must be one of {allowed}, got {value!r}", option=self.flag)
        return value


class SimulatorControls(abc.ABC):
    """The controls of a simulated actuator beyond read/write: the environment, injected
    disturbances, the link weight, the human's hand, a reset.  The control loop calls them
    from its command preparation (``make_plant``, off the tick) and at the start of a tick
    (the others); :meth:`Backend.simulator` gives them.  Implemented by
    :class:`~hardware.sim.SimBackend` and the emulated CAN device
    (:class:`~hardware.emulated_device.EmulatedSeaDevice`, thread-safe)."""

    resets_presets: bool = True
    """Whether a preset resets this actuator to its start by default (the simulator: as
    ``sealab sim``).  An emulated device stands in for hardware: it starts where it is, through
    the approach, unless a reset is asked for."""

    @property
    @abc.abstractmethod
    def plant_params(self) -> PlantParams:
        """The true plant's parameters."""

    @abc.abstractmethod
    def make_plant(self, params: PlantParams) -> Plant:
        """Build (not install) a plant with ``params`` for this tick rate: the costly part
        of :meth:`set_plant`, safe outside the tick."""

    @abc.abstractmethod
    def set_plant(self, params: PlantParams | Plant) -> None:
        """Replace the true plant, keeping the state and the time."""

    @abc.abstractmethod
    def set_weight(self, weight_kg: float) -> None:
        """Attach (> 0) or remove (0) the link weight, kg."""

    @abc.abstractmethod
    def set_environment(self, env: dict | Environment) -> None:
        """Free motion, a wall or a human (JSON form or an Environment)."""

    @abc.abstractmethod
    def set_human_hold(self, q_rad: float | None) -> None:
        """Hold the human's hand at ``q_rad`` (rad); ``None`` releases it."""

    @abc.abstractmethod
    def inject(self, spec: dict[str, Any] | Disturbance, *, relative: bool = True) -> Disturbance:
        """Add a disturbance (its times relative to now unless ``relative`` is False)."""

    @abc.abstractmethod
    def clear_disturbances(self) -> None:
        """Remove every injected disturbance."""

    @abc.abstractmethod
    def reset_state(self, q0_rad: float = 0.0) -> None:
        """Put the actuator at rest at ``q0_rad`` (rad); the next read returns that state."""

    @abc.abstractmethod
    def describe(self) -> dict[str, Any]:
        """The simulator's state for the status (plant, environment, disturbances, time)."""


_OPEN_STATES = (BackendState.ACTIVE, BackendState.SAFE_STOPPED, BackendState.FAULTED)


class Backend(abc.ABC):
    """Abstract actuator backend; see the module docstring for the lifecycle and the contract.

    Raises (from the public methods): :class:`~hardware.errors.BackendInitError`,
    :class:`~hardware.errors.BackendIOError`, :class:`~hardware.errors.BackendTimeoutError`,
    :class:`~hardware.errors.BackendStateError`, and ``ValueError`` for a non-finite torque.
    """

    name: ClassVar[str] = "backend"
    """Registry name of the backend class."""

    options: ClassVar[tuple[BackendOption, ...]] = ()
    """What the backend takes from the command line (see :meth:`from_options`)."""

    _state: BackendState = BackendState.CREATED  # class default: harmless if __init__ is skipped
    fault_reason: str = ""

    def __init__(self) -> None:
        self._state = BackendState.CREATED
        self.fault_reason: str = ""
        """Why the backend is FAULTED ("" otherwise)."""

    # ------------------------------------------------------------------ subclass hooks

    @abc.abstractmethod
    def _open(self) -> None:
        """Acquire the device or start the simulation."""

    @abc.abstractmethod
    def _read(self) -> Feedback:
        """Return the newest feedback."""

    @abc.abstractmethod
    def _write(self, tau_m_Nm: float) -> None:
        """Command the motor torque ``tau_m_Nm`` (finite, link side, N·m)."""

    @abc.abstractmethod
    def _safe_stop(self) -> None:
        """Bring the actuator to zero torque; must be idempotent."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release everything ``_open`` acquired (also after a partial ``_open``)."""

    def _resume(self) -> None:  # noqa: B027 - optional hook
        """Re-arm after a safe stop or a fault; raise to refuse. Default: nothing to do."""

    # ------------------------------------------------------------------ building

    @classmethod
    def from_options(cls, options: Mapping[str, Any] | None = None, *, tick_rate_hz: float) -> Backend:
        """Build (not open) this backend from option values by name, at ``tick_rate_hz`` (Hz).

        A declared option's value is parsed by it (:meth:`BackendOption.parse`: command-line
        text or a JSON value); other names the constructor accepts pass as they are (the
        ``--backend-options`` escape hatch).

        Raises:
            BackendOptionError: a name the backend does not take, a bad value, or a value the
                constructor refuses; the message and ``option`` name the option.
        """
        declared = {o.name: o for o in cls.options}
        params = inspect.signature(cls.__init__).parameters
        takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        named = {n for n, p in params.items()
                 if n != "self" and p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)}
        kwargs: dict[str, Any] = {}
        for key, value in (options or {}).items():
            if key == "tick_rate_hz":
                raise BackendOptionError("tick_rate_hz is the loop's tick rate (--rate), not a backend option",
                                         option=key)
            if key in declared:
                kwargs[key] = declared[key].parse(value)
            elif key in named or takes_any:
                kwargs[key] = value
            else:
                known = ", ".join(sorted(declared)) or "none"
                raise BackendOptionError(f"the {cls.name} backend has no option {key!r} (its options: {known})",
                                         option=key)
        if "tick_rate_hz" in named or takes_any:
            kwargs["tick_rate_hz"] = tick_rate_hz
        try:
            return cls(**kwargs)
        except (ValueError, TypeError, KeyError) as exc:
            msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            culprit = next((o for o in cls.options if o.name in kwargs and re.search(rf"\b{o.name}\b", str(msg))),
                           None)
            if culprit is not None:
                raise BackendOptionError(f"{culprit.flag}: {msg}", option=culprit.flag) from exc
            raise BackendOptionError(f"the {cls.name} backend refused its options: {msg}") from exc

    def simulator(self) -> SimulatorControls | None:
        """The simulator controls of this backend, or ``None`` (real hardware: the default)."""
        return None

    # ------------------------------------------------------------------ public API

    @property
    def state(self) -> BackendState:
        """Current lifecycle state."""
        return self._state

    @property
    def is_active(self) -> bool:
        """True when commands are accepted."""
        return self._state is BackendState.ACTIVE

    def open(self) -> Backend:
        """Open a CREATED backend and make it ACTIVE; return ``self``.

        Raises:
            BackendStateError: the backend is not CREATED.
            BackendInitError: ``_open`` failed (the backend is then CLOSED).
        """
        if self._state is not BackendState.CREATED:
            raise BackendStateError(
                f"{self.name}: open() needs CREATED, state is {self._state.value}"
            )
        try:
            self._open()
        except BaseException as exc:
            self._state = BackendState.CLOSED
            try:
                self._close()
            except Exception:  # noqa: BLE001 - the open error is the one to report
                pass
            if isinstance(exc, BackendInitError) or not isinstance(exc, Exception):
                raise
            raise BackendInitError(f"{self.name}: open failed: {exc}") from exc
        self._state = BackendState.ACTIVE
        return self

    def read(self) -> Feedback:
        """Return the newest feedback (ACTIVE, SAFE_STOPPED or FAULTED).

        Raises:
            BackendStateError: the backend is CREATED or CLOSED.
            BackendIOError: the read failed; the backend is now FAULTED.
            BackendTimeoutError: no fresh feedback in time; the state is unchanged.
        """
        if self._state not in _OPEN_STATES:
            raise BackendStateError(
                f"{self.name}: read() not allowed in state {self._state.value}"
            )
        try:
            return self._read()
        except BaseException as exc:
            err = self._on_io_error("read", exc)
            if err is exc:
                raise
            raise err  # noqa: B904 - __cause__ is set by _on_io_error

    def write(self, tau_m_Nm: float) -> None:
        """Command the motor torque, link side, N·m (ACTIVE only).

        Raises:
            BackendStateError: the backend is not ACTIVE (safe-stopped, faulted, closed...).
            ValueError: ``tau_m_Nm`` is NaN or infinite (nothing is sent).
            BackendIOError: the write failed; the backend is now FAULTED and safe-stopped.
            BackendTimeoutError: the device did not acknowledge in time; state unchanged.
        """
        if self._state is not BackendState.ACTIVE:
            raise BackendStateError(
                f"{self.name}: write() refused in state {self._state.value}"
            )
        if not math.isfinite(tau_m_Nm):
            raise ValueError(f"{self.name}: torque command must be finite, got {tau_m_Nm!r}")
        try:
            self._write(tau_m_Nm)
        except BaseException as exc:
            err = self._on_io_error("write", exc)
            if err is exc:
                raise
            raise err  # noqa: B904 - __cause__ is set by _on_io_error

    def safe_stop(self) -> None:
        """Command zero torque and hold the actuator safe; ACTIVE becomes SAFE_STOPPED.

        Does nothing on a CREATED or CLOSED backend; a FAULTED backend stays FAULTED.

        Raises:
            BackendIOError: the stop could not be delivered; the backend is now FAULTED.
        """
        if self._state not in _OPEN_STATES:
            return
        try:
            self._safe_stop()
        except Exception as exc:
            self._fault(f"safe stop failed: {exc}")
            if isinstance(exc, BackendIOError):
                raise
            raise BackendIOError(f"{self.name}: safe stop failed: {exc}") from exc
        if self._state is BackendState.ACTIVE:
            self._state = BackendState.SAFE_STOPPED

    def resume(self) -> None:
        """Make a SAFE_STOPPED or FAULTED backend ACTIVE again.

        Raises:
            BackendStateError: the backend is not SAFE_STOPPED or FAULTED, or ``_resume``
                refused (the state is then unchanged).
        """
        if self._state not in (BackendState.SAFE_STOPPED, BackendState.FAULTED):
            raise BackendStateError(
                f"{self.name}: resume() not allowed in state {self._state.value}"
            )
        try:
            self._resume()
        except BackendError:
            raise
        except Exception as exc:
            raise BackendStateError(f"{self.name}: cannot resume: {exc}") from exc
        self._state = BackendState.ACTIVE
        self.fault_reason = ""

    def close(self) -> None:
        """Safe-stop (best effort) and release the backend; safe to call twice.

        Raises:
            BackendIOError: ``_close`` failed (the backend is CLOSED anyway).
        """
        state = self._state
        if state is BackendState.CLOSED:
            return
        self._state = BackendState.CLOSED
        if state is BackendState.CREATED:
            return
        try:
            self._safe_stop()
        except Exception:  # noqa: BLE001 - closing anyway; _close must make it safe
            pass
        try:
            self._close()
        except BackendError:
            raise
        except Exception as exc:
            raise BackendIOError(f"{self.name}: close failed: {exc}") from exc

    # ------------------------------------------------------------------ helpers

    def _fault(self, reason: str) -> None:
        if self._state in _OPEN_STATES:
            self._state = BackendState.FAULTED
        self.fault_reason = reason

    def _on_io_error(self, what: str, exc: BaseException) -> BaseException:
        """Classify ``exc`` from a hook, update the state, return the exception to raise."""
        if isinstance(exc, BackendTimeoutError):
            return exc
        if isinstance(exc, TimeoutError):
            err: BaseException = BackendTimeoutError(f"{self.name}: {what} timed out: {exc}")
            err.__cause__ = exc
            return err
        if isinstance(exc, BackendIOError):
            err = exc
        elif isinstance(exc, OSError):
            err = BackendIOError(f"{self.name}: {what} failed: {exc}")
            err.__cause__ = exc
        elif isinstance(exc, Exception):
            err = exc  # a bug in the backend: fault it, keep the original exception
        else:
            return exc  # KeyboardInterrupt, SystemExit: not a backend fault
        self._fault(f"{what} failed: {exc}")
        try:
            self._safe_stop()
        except Exception:  # noqa: BLE001 - already faulted; report the original error
            pass
        return err

    def __enter__(self) -> Backend:
        if self._state is BackendState.CREATED:
            self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_state", BackendState.CLOSED) in _OPEN_STATES:
            warnings.warn(
                f"{type(self).__name__} was not closed; closing it now",
                ResourceWarning,
                stacklevel=2,
            )
            try:
                self.close()
            except Exception:  # noqa: BLE001 - nothing to report to in a finaliser
                pass

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} {self._state.value}>"
