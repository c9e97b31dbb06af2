"""An emulated SEA motor driver: the simulator behind the CAN protocol on a python-can bus.

:class:`EmulatedSeaDevice` runs a thread that speaks the device side of
``docs/can-protocol.md`` on any python-can bus (by default a private ``virtual`` channel,
in-process): it answers SEA_CONFIG with SEA_HEARTBEAT and an Initial SEA_FB, answers every
valid SEA_CMD with one SEA_FB, sends a heartbeat every 100 ms and on every state change,
and runs the command watchdog on wall time (no valid command for the watchdog timeout while
ENABLED → zero torque, FAULT/WATCHDOG, latched until a ClearFault command).

Physics: a :class:`~hardware.sim.SimBackend` (plant, environment, disturbances, quantised
encoders) advanced **one tick per received command** (the command's torque held over the
tick), so a run is deterministic whatever the wall-clock timing.  ``latch`` chooses which
sample a SEA_FB reports:

- ``"end"`` (default): the encoders at the end of the commanded tick — the sample the host
  reads at its next tick, exactly what :class:`SimBackend` returns (a closed loop over the
  emulated bus reproduces the simulator up to the 0.5 mN·m torque quantisation);
- ``"receive"``: the encoders when the command arrived, as a real driver latches them
  (the host then sees samples one tick old).

Frame timing (``emulate_timing``): a frame of L bytes occupies the bus for
:func:`~hardware.can_protocol.frame_bits` bit times (worst-case stuffing) at ``bitrate``;
an answer is complete on the bus when the command frame has been received, the processing
delay passed and the answer frame itself been transmitted (and no earlier than the previous
frame ended).  On a ``virtual`` bus the answer is sent at once, stamped with that **arrival
time** (wall clock, ``Message.timestamp``); the receiver must not use it earlier (the
:class:`~hardware.can_backend.EmulatedCanBackend` waits for the stamp), which keeps the
timing exact without a second thread wake-up per tick.  The stamp is the model's time, as a
driver's firmware with a fixed processing time would meet it, even when this thread ran late
(it shares the host's CPUs; ``stats.late_answers``/``max_lag_s`` count that).  On other buses (e.g. socketcan
``vcan0``, whose kernel stamps frames itself) the device sleeps until the arrival time
before sending (the sleep may overshoot by the OS timer latency, never undershoot).

The simulator controls of :class:`SimBackend` (:class:`~hardware.base.SimulatorControls`:
``make_plant``, ``set_plant``, ``set_weight``, ``set_environment``, ``set_human_hold``,
``inject``, ``clear_disturbances``, ``reset_state``, ``describe``, ``plant_params``) are
available here, thread-safe, so the control loop can drive the emulated actuator as it drives
the simulator (``EmulatedCanBackend.simulator()`` returns the device).  Test hooks:
:meth:`drop_feedback`, :meth:`set_estop`.
"""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import can

from control_core.disturbances import Disturbance
from control_core.params import PlantParams, SensorParams
from control_core.plant import Environment, Plant
from hardware.base import Feedback, SimulatorControls
from hardware.can_protocol import (
    PROTOCOL_VERSION,
    DeviceState,
    EncoderScale,
    FaultCode,
    FeedbackFrame,
    FrameKind,
    HeartbeatFrame,
    ProtocolError,
    classify,
    decode_command,
    decode_config,
    encode_feedback,
    encode_heartbeat,
    frame_bits,
    frame_id,
)
from hardware.sim import SimBackend

__all__ = ["DeviceStats", "EmulatedSeaDevice", "TrueSample", "run_device_process"]


@dataclass(slots=True)
class TrueSample:
    """The simulator's true state behind one SEA_FB (what a real driver cannot report)."""

    t_s: float
    """Simulated time of the sample, s."""
    q_rad: float
    theta_rad: float
    tau_s_Nm: float
    tau_dis_Nm: float
    tau_env_Nm: float

    @classmethod
    def of(cls, fb: Feedback) -> TrueSample:
        return cls(fb.t_s, fb.q_true_rad, fb.theta_true_rad, fb.tau_s_true_Nm, fb.tau_dis_Nm, fb.tau_env_Nm)

    def apply_to(self, fb: Feedback) -> Feedback:
        """``fb`` (a reading over the bus) with these true signals and the simulated time."""
        fb.t_s = self.t_s
        fb.q_true_rad = self.q_rad
        fb.theta_true_rad = self.theta_rad
        fb.tau_s_true_Nm = self.tau_s_Nm
        fb.tau_dis_Nm = self.tau_dis_Nm
        fb.tau_env_Nm = self.tau_env_Nm
        return fb


@dataclass(slots=True)
class DeviceStats:
    """Counters of the emulated device (cumulative since :meth:`EmulatedSeaDevice.start`)."""

    commands: int = 0
    """Valid SEA_CMD frames received."""
    invalid_commands: int = 0
    """SEA_CMD frames rejected (bad length, reserved bits, before configuration)."""
    configs: int = 0
    feedback_sent: int = 0
    feedback_dropped: int = 0
    """SEA_FB frames withheld by :meth:`EmulatedSeaDevice.drop_feedback`."""
    heartbeats: int = 0
    watchdog_trips: int = 0
    bus_bits: int = 0
    """Bits of every frame seen or sent (worst-case stuffing)."""
    reply_delays_s: list[float] = field(default_factory=list)
    """Reply delay of each answer (command queued -> answer complete on the bus), s (timing
    emulation only; the first 500 000)."""
    late_answers: int = 0
    """Answers this thread prepared after their frame should already have been complete on
    the bus (the emulator was descheduled or waited for the GIL)."""
    max_lag_s: float = 0.0
    """The longest such lag, s."""


class EmulatedSeaDevice(SimulatorControls):
    """The device side of the SEA CAN protocol around a :class:`SimBackend`.

    It stands in for hardware: presets do not reset it unless asked (``resets_presets``).

    Keyword-only parameters: ``interface``/``channel`` and ``**bus_kwargs`` for ``can.Bus``
    (default: a fresh private ``virtual`` channel, see :attr:`channel`); ``bitrate`` bit/s
    (frame timing); ``node_id`` 1..15; ``tick_rate_hz`` (the plant advances 1/tick_rate_hz
    per command); ``plant``, ``sensors``, ``environment``, ``q0_rad`` as for SimBackend;
    ``tau_max_Nm`` the driver's own torque limit (link side); ``latch`` ``"end"`` or
    ``"receive"`` (see the module docstring); ``emulate_timing``; ``processing_delay_s``;
    ``heartbeat_period_s``; ``protocol_version`` (to test a mismatch).

    Raises:
        ValueError: a bad parameter.
    """

    resets_presets = False

    def __init__(self, *, interface: str = "virtual", channel: str | int | None = None,
                 bitrate: int = 1_000_000, node_id: int = 1, tick_rate_hz: float = 2000.0,
                 plant: PlantParams | None = None, sensors: SensorParams | None = None,
                 environment: dict | Environment | None = None, q0_rad: float = 0.0,
                 tau_max_Nm: float = 8.0, latch: str = "end", emulate_timing: bool = True,
                 processing_delay_s: float = 20e-6, heartbeat_period_s: float = 0.1,
                 protocol_version: int = PROTOCOL_VERSION, **bus_kwargs: Any) -> None:
        if latch not in ("end", "receive"):
            raise ValueError(f"latch must be 'end' or 'receive', got {latch!r}")
        if not (bitrate > 0):
            raise ValueError(f"bitrate must be > 0 bit/s, got {bitrate!r}")
        if not (tau_max_Nm > 0):
            raise ValueError(f"tau_max_Nm must be > 0, got {tau_max_Nm!r}")
        if not (heartbeat_period_s > 0):
            raise ValueError(f"heartbeat_period_s must be > 0, got {heartbeat_period_s!r}")
        self.interface = interface
        self.channel: str | int = channel if channel is not None else f"sealab-emulated-{uuid.uuid4().hex[:12]}"
        """Bus channel (the private virtual channel name when none was given)."""
        self.bitrate = int(bitrate)
        self.node_id = node_id
        self._cmd_id = frame_id(FrameKind.CMD, node_id)
        self._fb_id = frame_id(FrameKind.FB, node_id)
        self._cfg_id = frame_id(FrameKind.CONFIG, node_id)
        self._hb_id = frame_id(FrameKind.HEARTBEAT, node_id)
        self.bus_kwargs = bus_kwargs
        self.latch = latch
        self.emulate_timing = emulate_timing
        self._stamp = emulate_timing and interface == "virtual"
        """Timing by arrival stamps (virtual bus) instead of sleeping before each answer."""
        self.processing_delay_s = float(processing_delay_s)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.protocol_version = protocol_version
        self.tau_max_Nm = float(tau_max_Nm)
        self.sim = SimBackend(plant=plant, sensors=sensors, tick_rate_hz=tick_rate_hz,
                              environment=environment, q0_rad=q0_rad)
        """The simulator behind the device (prefer the thread-safe methods below)."""
        self.scale = EncoderScale.from_sensors(self.sim.sensors)
        self.stats = DeviceStats()
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._bus: can.BusABC | None = None
        # protocol state (device thread; read by others under the lock)
        self._state = DeviceState.UNCONFIGURED
        self._fault = FaultCode.NONE
        self._token = 0
        self._watchdog_s = 0.0
        self._limit_Nm = self.tau_max_Nm
        self._tau_Nm = 0.0
        self._last_cmd_s = 0.0
        self._estop = False
        self._drop = 0
        self.resets = 0
        """How many times :meth:`reset_state` was called (the host side re-syncs on a change)."""
        self.reset_after_seq: int | None = None
        """Seq of the last SEA_CMD handled before the latest reset (its answer is the old state)."""
        self._last_seq: int | None = None
        self._sample: Feedback | None = None  # newest simulator sample (end of the last tick)
        self._true: list[TrueSample | None] = [None] * 256  # by SEA_FB seq
        self._bus_free_s = 0.0
        self._clock_offset_s = 0.0

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> EmulatedSeaDevice:
        """Open the bus and start answering; returns ``self``.

        Raises:
            can.CanError: the bus cannot be opened.
        """
        if self._thread is not None:
            return self
        kwargs = dict(self.bus_kwargs)
        if self._stamp:
            kwargs["preserve_timestamps"] = True  # the receiver sees our arrival stamps
        self._bus = can.Bus(interface=self.interface, channel=self.channel, **kwargs)
        try:
            self._bus.set_filters([{"can_id": self._cmd_id, "can_mask": 0x7FF, "extended": False},
                                   {"can_id": self._cfg_id, "can_mask": 0x7FF, "extended": False}])
        except Exception:  # noqa: BLE001 - a bus without filters still works (filtered below)
            pass
        with self._lock:
            self.sim.open()
            self._sample = self.sim.read()  # the initial state (SimBackend's first read does not step)
        self._clock_offset_s = time.time() - time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"sea-device-{self.node_id}", daemon=True)
        self._thread.start()
        return self

    @property
    def bound_channel(self) -> str:
        """The channel the device answers on: :attr:`channel`, with the port it bound when it
        listens on a sealab-tcp ``HOST:0`` (known once :meth:`start` opened the bus)."""
        port = getattr(self._bus, "port", None)
        if self.interface == "sealab-tcp" and isinstance(port, int) and port > 0:
            return f"{self.channel.rsplit(':', 1)[0]}:{port}"
        return self.channel

    def stop(self) -> None:
        """Stop the thread and release the bus; safe to call twice."""
        t = self._thread
        self._thread = None
        self._stop.set()
        if t is not None:
            t.join(timeout=2.0)
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()
        with self._lock:
            self._tau_Nm = 0.0
            if self.sim.is_active:
                self.sim.close()

    def __enter__(self) -> EmulatedSeaDevice:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """True while the device thread answers."""
        return self._thread is not None and self._thread.is_alive()

    # -- observation ------------------------------------------------------------------
    @property
    def state(self) -> DeviceState:
        """Protocol state (UNCONFIGURED, DISABLED, ENABLED, FAULT)."""
        return self._state

    @property
    def fault_code(self) -> FaultCode:
        """Why the device is in FAULT (NONE otherwise)."""
        return self._fault

    @property
    def applied_torque_Nm(self) -> float:
        """Torque the driver currently applies (link side), N·m."""
        return self._tau_Nm

    @property
    def watchdog_timeout_s(self) -> float:
        """Watchdog timeout in force, s (0 before configuration)."""
        return self._watchdog_s

    def true_sample(self, seq: int) -> TrueSample | None:
        """The true state behind the newest SEA_FB with ``seq`` (None if none was sent)."""
        return self._true[seq & 0xFF]

    def bus_load(self, elapsed_s: float) -> float:
        """Fraction of the bus used by the frames seen and sent over ``elapsed_s``."""
        return self.stats.bus_bits / (self.bitrate * elapsed_s) if elapsed_s > 0 else 0.0

    # -- test hooks -------------------------------------------------------------------
    def drop_feedback(self, n: int) -> None:
        """Withhold the next ``n`` SEA_FB answers (a lost-frame burst); commands still act."""
        with self._lock:
            self._drop = int(n)

    def set_estop(self, engaged: bool) -> None:
        """Engage (FAULT/ESTOP, zero torque) or release the emergency-stop input; a released
        estop still needs a ClearFault command."""
        with self._lock:
            self._estop = bool(engaged)
            if engaged and self._state is not DeviceState.UNCONFIGURED:
                self._enter_fault(FaultCode.ESTOP)

    # -- simulator controls (the SimBackend ones, thread-safe) ---------------------------
    @property
    def plant_params(self) -> PlantParams:
        return self.sim.plant_params

    @property
    def plant(self) -> Plant:
        return self.sim.plant

    @property
    def t_s(self) -> float:
        """Simulated time, s."""
        return self.sim.t_s

    def make_plant(self, params: PlantParams) -> Plant:
        """See :meth:`SimBackend.make_plant` (builds, does not install; no lock needed)."""
        return self.sim.make_plant(params)

    def set_plant(self, params: Any) -> None:
        """See :meth:`SimBackend.set_plant` (``PlantParams`` or a plant from :meth:`make_plant`)."""
        with self._lock:
            self.sim.set_plant(params)

    def set_weight(self, weight_kg: float) -> None:
        """See :meth:`SimBackend.set_weight`."""
        with self._lock:
            self.sim.set_weight(weight_kg)

    def set_environment(self, env: dict | Environment) -> None:
        """See :meth:`SimBackend.set_environment`."""
        with self._lock:
            self.sim.set_environment(env)

    def set_human_hold(self, q_rad: float | None) -> None:
        """See :meth:`SimBackend.set_human_hold`."""
        with self._lock:
            self.sim.set_human_hold(q_rad)

    def inject(self, spec: dict[str, Any] | Disturbance, *, relative: bool = True) -> Disturbance:
        """See :meth:`SimBackend.inject`."""
        with self._lock:
            return self.sim.inject(spec, relative=relative)

    def clear_disturbances(self) -> None:
        """See :meth:`SimBackend.clear_disturbances`."""
        with self._lock:
            self.sim.clear_disturbances()

    def reset_state(self, q0_rad: float = 0.0) -> None:
        """See :meth:`SimBackend.reset_state` (the next SEA_FB reports the new state)."""
        with self._lock:
            self.sim.reset_state(q0_rad)
            self.reset_after_seq = self._last_seq
            self.resets += 1

    def describe(self) -> dict[str, Any]:
        """:meth:`SimBackend.describe` plus the device state."""
        with self._lock:
            out = self.sim.describe()
        out["device"] = {"state": self._state.name, "fault": self._fault.name, "node_id": self.node_id,
                         "channel": str(self.channel), "bitrate": self.bitrate}
        return out

    # -- device thread ------------------------------------------------------------------
    def _run(self) -> None:
        _fine_timer_slack()
        bus = self._bus
        assert bus is not None
        mono = time.monotonic
        next_hb = mono() + self.heartbeat_period_s
        while not self._stop.is_set():
            now = mono()
            timeout = min(next_hb - now, 0.05)
            if self._state is DeviceState.ENABLED:
                timeout = min(timeout, self._last_cmd_s + self._watchdog_s - now)
            try:
                msg = bus.recv(timeout=max(timeout, 0.0))
            except can.CanError:
                if self._stop.is_set():
                    return
                raise
            now = mono()
            if msg is not None:
                self._handle(bus, msg, now)
                now = mono()
            # the watchdog expires only when the wait for a command timed out (a slow tick of
            # this thread must not count as a missing command: one may be queued)
            elif self._state is DeviceState.ENABLED and now - self._last_cmd_s >= self._watchdog_s:
                with self._lock:
                    self.stats.watchdog_trips += 1
                    self._enter_fault(FaultCode.WATCHDOG)
                self._send_heartbeat(bus)
            if now >= next_hb:
                self._send_heartbeat(bus)
                next_hb = max(next_hb + self.heartbeat_period_s, now)

    def _enter_fault(self, code: FaultCode) -> None:
        self._state = DeviceState.FAULT
        self._fault = code
        self._tau_Nm = 0.0

    def _send(self, bus: can.BusABC, arbitration_id: int, data: bytes, arrival_s: float | None = None) -> None:
        self.stats.bus_bits += frame_bits(len(data))
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        # wall-clock stamp: when the frame is complete on the bus (virtual bus, see ARRIVAL)
        msg.timestamp = time.time() if arrival_s is None else arrival_s + self._clock_offset_s
        bus.send(msg)

    def _send_heartbeat(self, bus: can.BusABC) -> None:
        hb = HeartbeatFrame(state=self._state, fault_code=self._fault, token=self._token,
                            watchdog_timeout_s=self._watchdog_s, torque_limit_Nm=self._limit_Nm,
                            protocol_version=self.protocol_version)
        self.stats.heartbeats += 1
        self._send(bus, self._hb_id, encode_heartbeat(hb))

    def _feedback_frame(self, sample: Feedback, seq: int, *, limited: bool = False, initial: bool = False) -> bytes:
        sc = self.scale
        st = self._state
        self._true[seq] = TrueSample.of(sample)
        return encode_feedback(FeedbackFrame(
            motor_counts=sc.motor_counts(sample.theta_true_rad), link_counts=sc.link_counts(sample.q_true_rad),
            seq=seq, enabled=st is DeviceState.ENABLED, fault=st is DeviceState.FAULT, torque_limited=limited,
            watchdog=self._fault is FaultCode.WATCHDOG, estop=self._estop, initial=initial))

    def _handle(self, bus: can.BusABC, msg: can.Message, now_s: float) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        kind_node = classify(msg.arbitration_id)
        if kind_node is None or kind_node[1] != self.node_id:
            return
        kind = kind_node[0]
        self.stats.bus_bits += frame_bits(len(msg.data))
        if kind is FrameKind.CONFIG:
            self._handle_config(bus, msg)
        elif kind is FrameKind.CMD:
            self._handle_command(bus, msg, now_s)

    def _handle_config(self, bus: can.BusABC, msg: can.Message) -> None:
        self.stats.configs += 1
        try:
            cfg = decode_config(msg.data)
        except ProtocolError:
            return
        ok = (cfg.protocol_version == self.protocol_version and cfg.token != 0
              and cfg.watchdog_timeout_s > 0)
        with self._lock:
            if not ok:
                if self._state is not DeviceState.FAULT:
                    self._fault = FaultCode.CONFIG_REJECTED
                self._send_heartbeat(bus)
                return
            self._token = cfg.token
            self._watchdog_s = cfg.watchdog_timeout_s
            self._limit_Nm = min(cfg.torque_limit_Nm, self.tau_max_Nm)
            self._tau_Nm = 0.0
            # a new session clears a watchdog fault (the previous host went away) and a
            # rejected-config code; any other fault stays latched
            if self._state is not DeviceState.FAULT or self._fault is FaultCode.WATCHDOG:
                self._state = DeviceState.DISABLED
                self._fault = FaultCode.NONE
            sample = self._sample
            assert sample is not None
            data = self._feedback_frame(sample, cfg.token, initial=True)
            self._send_heartbeat(bus)
            self._send(bus, self._fb_id, data)

    def _handle_command(self, bus: can.BusABC, msg: can.Message, now_s: float) -> None:
        if self._state is DeviceState.UNCONFIGURED:
            self.stats.invalid_commands += 1
            return
        try:
            cmd = decode_command(msg.data)
        except ProtocolError:
            self.stats.invalid_commands += 1
            return
        timing = self.emulate_timing
        if timing:
            # when the command frame finished on the bus (it was queued at msg.timestamp)
            t_tx = min(msg.timestamp - self._clock_offset_s, now_s) if msg.timestamp else now_s
            t_rx = max(t_tx, self._bus_free_s) + frame_bits(len(msg.data)) / self.bitrate
        with self._lock:
            self.stats.commands += 1
            self._last_cmd_s = now_s
            self._last_seq = cmd.seq
            before = self._state
            st = before
            if cmd.clear_fault and not cmd.enable and st is DeviceState.FAULT and not self._estop:
                st = DeviceState.DISABLED
                self._fault = FaultCode.NONE
            if st is DeviceState.DISABLED and cmd.enable:
                st = DeviceState.ENABLED
            elif st is DeviceState.ENABLED and not cmd.enable:
                st = DeviceState.DISABLED
            self._state = st
            limited = False
            tau = 0.0
            if st is DeviceState.ENABLED:
                lim = self._limit_Nm
                tau = cmd.torque_Nm
                if tau > lim:
                    tau, limited = lim, True
                elif tau < -lim:
                    tau, limited = -lim, True
            self._tau_Nm = tau
            sim = self.sim
            latched = self._sample
            sim.write(tau)
            self._sample = sim.read()  # one tick under the torque just received
            reported = self._sample if self.latch == "end" else latched
            assert reported is not None
            data = self._feedback_frame(reported, cmd.seq, limited=limited)
            drop = self._drop > 0
            if drop:
                self._drop -= 1
        if timing:
            # the answer is on the bus processing_delay_s after the command was received and
            # complete one frame time later: a driver's firmware answers in fixed time.  With
            # arrival stamps that model time is the stamp even when this thread got the CPU
            # late (it shares the host's machine; a real driver does not); when it must send
            # in real time (no stamps) its own latency delays the frame.
            t_done = self._answer_at(t_rx, frame_bits(len(data)) / self.bitrate)
        if drop:
            self.stats.feedback_dropped += 1
        else:
            self.stats.feedback_sent += 1
            self._send(bus, self._fb_id, data, t_done if timing else None)
            if timing:
                delays = self.stats.reply_delays_s
                if len(delays) < 500_000:
                    delays.append(t_done - t_tx)
        if st is not before:
            self._send_heartbeat(bus)


    def _answer_at(self, t_rx_s: float, frame_s: float) -> float:
        """When an answer of ``frame_s`` bus time to a frame complete at ``t_rx_s`` is complete
        on the bus (monotonic s): ``processing_delay_s`` later, no earlier than the bus is free,
        plus its frame time.  Counts a late answer (this thread came past that time); without
        arrival stamps it sleeps until then (late: its own lag delays the frame).  Also the
        emulated drivers' (:class:`~hardware.driver_emulation.EmulatedDriver`)."""
        t_done = max(t_rx_s + self.processing_delay_s, self._bus_free_s) + frame_s
        lag = time.monotonic() - t_done
        if lag > 0:
            self.stats.late_answers += 1
            self.stats.max_lag_s = max(self.stats.max_lag_s, lag)
            if not self._stamp:
                t_done += lag
        self._bus_free_s = t_done
        if not self._stamp:
            _sleep_until(t_done)
        return t_done


def _fine_timer_slack() -> None:
    """Ask Linux for a 1 ns timer slack on the calling thread (default 50 µs), so the
    frame-timing sleeps end on time; silently does nothing elsewhere."""
    try:
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        libc.prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


def _sleep_until(t_s: float) -> None:
    """Sleep until ``time.monotonic() >= t_s`` (may overshoot by the timer latency)."""
    while True:
        dt = t_s - time.monotonic()
        if dt <= 0:
            return
        time.sleep(dt)


def run_device_process(*, channel: str, interface: str = "sealab-tcp", listen: bool = False,
                       bitrate: int = 1_000_000, tick_rate_hz: float = 2000.0, status_interval_s: float = 0.005,
                       rt_priority: int = 70, cpu: int | None = 0) -> int:
    """Run the emulated SEA as a process of its own, on a bus between processes, until
    SIGTERM/SIGINT (``sealab emulated-device``; the command line parses the arguments)::

        sealab emulated-device --interface sealab-tcp --channel 127.0.0.1:29536 --listen

    It prints one JSON line every ``status_interval_s`` s — ``{"t_s": monotonic s, "state",
    "fault", "tau_Nm": applied torque}`` — on stdout; the first also gives ``"channel"``, the
    one it answers on (``--listen`` on ``127.0.0.1:0``: the free port it bound).  Like a
    driver's firmware it asks for SCHED_FIFO ``rt_priority`` on ``cpu`` (None: any CPU; a
    warning on stderr when refused).
    Killing the host's control process leaves this one running: its watchdog then zeroes the
    torque.  Returns the exit status (0).

    Raises:
        ValueError: a bad parameter (see :class:`EmulatedSeaDevice`).
        can.CanError: the bus cannot be opened.
    """
    import json
    import os
    import signal
    import sys

    if not status_interval_s > 0:
        raise ValueError(f"status_interval_s must be > 0, got {status_interval_s!r}")
    extra = {"listen": True} if listen else {}
    dev = EmulatedSeaDevice(interface=interface, channel=channel, bitrate=bitrate, tick_rate_hz=tick_rate_hz,
                            **extra)
    try:  # like a driver's firmware: real-time, and off the control loop's CPU
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
    except (OSError, AttributeError, ValueError) as exc:
        print(f"emulated device: warning: no real-time scheduling ({exc})", file=sys.stderr)
    # a flag, not a threading.Event: a handler that sets an Event can wait forever for the
    # event's lock, held by the main thread it interrupted inside Event.wait
    stop = {"stop": False}

    def on_signal(_signum: int, _frame: object) -> None:
        stop["stop"] = True

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    dev.start()
    first: dict[str, str] = {"channel": dev.bound_channel}
    try:
        while not stop["stop"]:
            print(json.dumps({"t_s": time.monotonic(), "state": dev.state.name, "fault": dev.fault_code.name,
                              "tau_Nm": dev.applied_torque_Nm, **first}), flush=True)
            first = {}
            next_s = time.monotonic() + status_interval_s
            while not stop["stop"] and time.monotonic() < next_s:
                time.sleep(min(0.05, status_interval_s))
    except BrokenPipeError:
        pass
    finally:
        dev.stop()
    return 0
