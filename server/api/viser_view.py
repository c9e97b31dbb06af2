"""The viser 3D view of the SEA and its gain GUI, fed from the shared-memory ring.

    view = ViserView(client, port=8081, set_params=..., set_human_hold=...)
    view = ViserView.for_hub(hub, port=8081)   # or wired to a server.api.hub.Hub, as `sealab serve` does
    view.start()          # viser's server on ``port`` + a refresh thread at ``refresh_hz``
    ...
    view.stop()           # safe to call twice

The scene (schematic, not to scale — the real weight sits 0.05 m from the axis and the
spring twist is invisible at true scale)::

    world frame: +Z up, joint axis along world Y; q = 0 is the link horizontal along +X,
    positive q lifts the link (gravity τ_g = m g l cos q pulls it towards negative q).

    /sea/motor               rotor cylinder behind the joint (y < 0)
    /sea/motor/theta         its mark (a radial bar) at θ, the motor angle referred to the
                             link side (reducer output, directly comparable with q; the motor
                             shaft itself turns N = 20 times as far), drawn as
                             q + gain·(θ − q) so the spring deflection is visible
    /sea/spring              a helix between rotor and link hub whose ends sit at the drawn θ
                             and at q: its twist is gain·(θ − q) (gain = SPRING_TWIST_GAIN = 20
                             by default; real deflections are ~1°/N·m); its colour goes
                             green → red with |τ_s| / τ_max
    /sea/link                the link, a 0.3 m bar rotating by q, with
    /sea/link/weight         the weight drawn at its tip
    /sea/wall                a plate at q_wall (visible when status["sim"]["environment"] is a wall)
    /sea/human_target        ghost of the held hand target (visible while the handle is held)
    /sea/human_handle        the "human" of fig6c: a rotation gizmo about the joint axis

The scene is drawn (at ``refresh_hz``) only while a client of viser watches it: with none,
the refresh thread still reads the loop's status and syncs the widgets, but sends no scene
update (drawing for nobody cost an idle ``sealab serve`` 3–5 % of a core).  A client that
connects gets the scene as last drawn, and the next frame ≤ 1/``refresh_hz`` s later.

Angles shown are the simulator truth (``q_true_rad``, ``theta_true_rad``) and fall back to
the measured ``q_rad``/``theta_rad`` when the truth is NaN (hardware).

GUI ↔ loop sync (both ways, no echo):

* a user edit of a widget (a viser event with ``event.client`` set) queues
  ``{name: value}``; one worker thread sends the merged pending edits through
  ``set_params`` (so a dragged slider sends the newest value, never a backlog);
* the refresh thread polls ``seg.status_version``; on viser's event loop (so in order with
  the browsers' updates) the widgets that differ from the loop's config are set to it.
  Server-side assignments fire viser's
  callbacks with ``event.client is None`` and are ignored, so they are never sent back.
  A name with an edit pending, in flight or younger than ``EDIT_HOLD_S`` is not
  overwritten (the loop has not published it yet); a rejected edit snaps back to the
  loop's value.

Dragging the handle: viser ≥ 1.1 reports transform-control drags with
``event.phase`` = ``start`` / ``update`` / ``end``.  ``start``/``update`` call
``set_human_hold(angle_rad)`` (angle about the joint axis, clipped to ±π), ``end`` calls
``set_human_hold(None)``; so do the disconnect of the dragging browser tab and the
"release hand" button.  Holds go through the same worker as the params (newest wins).
While not dragged the gizmo follows q, so grabbing it starts where the link is.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from control_core.limits import CHOICES, PARAM_LIMITS, check_updates
from server.ipc.client import LoopClient

__all__ = ["ViserView", "GUI_FOLDER", "GUI_PARAMS", "LINK_LENGTH_M", "SPRING_TWIST_GAIN", "EDIT_HOLD_S"]

LINK_LENGTH_M = 0.3  #: drawn link length (the real weight arm is 0.05 m)
SPRING_TWIST_GAIN = 20.0  #: drawn spring twist = gain × (θ − q)
EDIT_HOLD_S = 0.5  #: a user-edited widget is not overwritten by the loop's config for this long, s
TEXT_RATE_HZ = 5.0  #: rate of the read-only status text, Hz

#: (folder, dotted name, widget kinds) of the GUI.  "slider" uses PARAM_LIMITS min/max/step;
#: parameters marked ``log`` in PARAM_LIMITS also get a "number" box for exact entry
#: (viser sliders are linear); CHOICES names get a "dropdown".
GUI_PARAMS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Position control", ("position.g_smc_rad_s", "position.rho_Nm", "position.epsilon_rad",
                          "position.switching")),
    ("Disturbance observer", ("observer.g_dob_rad_s",)),
    ("Force control", ("force.c0_rad_s", "force.rho_Nm", "force.switching")),
)

GUI_FOLDER = "Gains, status, hand"
"""The one top-level folder of the GUI (collapsed at start, see :meth:`ViserView._build_gui`)."""

_MODE_NAMES = {0: "idle", 1: "position", 2: "force"}
_UNSET = object()  # no hold change pending


def _quat_about_joint(angle_rad: float) -> tuple[float, float, float, float]:
    """wxyz of a rotation by ``angle_rad`` about the joint axis (world −Y: +X turns to +Z)."""
    h = 0.5 * angle_rad
    return (math.cos(h), 0.0, -math.sin(h), 0.0)


def _angle_about_joint(wxyz: Any) -> float:
    """Inverse of :func:`_quat_about_joint` (off-axis parts ignored), wrapped to (−π, π]."""
    w, _, y, _ = (float(v) for v in wxyz)
    a = -2.0 * math.atan2(y, w)
    return math.atan2(math.sin(a), math.cos(a))


def _finite_or(primary: float, fallback: float) -> float:
    return primary if math.isfinite(primary) else fallback


def _helix(theta_end_rad: float, q_end_rad: float, *, y0: float, y1: float, radius: float,
           turns: float = 4.0, n: int = 64) -> np.ndarray:
    """Points (n, 3) of a coil about the joint axis from y0 (angle θ) to y1 (angle q)."""
    s = np.linspace(0.0, 1.0, n)
    phi = 2.0 * math.pi * turns * s + theta_end_rad + (q_end_rad - theta_end_rad) * s
    # rotation about −Y by phi maps +X to (cos φ, 0, sin φ)
    return np.stack([radius * np.cos(phi), y0 + (y1 - y0) * s, radius * np.sin(phi)], axis=1).astype(np.float32)


def _torque_colour(frac: float) -> tuple[int, int, int]:
    """Green (0) → yellow → red (≥ 1), quantised so unchanged colours are not resent."""
    f = min(max(frac, 0.0), 1.0)
    f = round(f * 20) / 20
    if f < 0.5:
        return (int(60 + 390 * f), 190, 60)
    return (255, int(190 - 300 * (f - 0.5)), 50)


@dataclass
class _Binding:
    name: str
    kind: str  # "slider" | "number" | "dropdown"
    handle: Any


@dataclass
class ViewStats:
    """Refresh-thread counters: its frames (the loop's status read, the widgets synced), those
    that drew the scene (only while a client watches), its CPU time and wall time, s."""

    frames: int = 0
    drawn: int = 0
    cpu_s: float = 0.0
    wall_s: float = 0.0
    errors: int = 0

    @property
    def cpu_fraction(self) -> float:
        return self.cpu_s / self.wall_s if self.wall_s > 0 else 0.0


class ViserView:
    """Live 3D view + gain GUI of the loop behind ``client``, served by viser on ``port``.

    Args:
        client: attached :class:`~server.ipc.client.LoopClient` (only read here, except via the
            two callables).
        host, port: where viser's own server binds (the FastAPI proxy reaches it there).
            viser moves to the next free port if ``port`` is taken: read :attr:`port`.
        set_params: called with ``{dotted name: value}`` for a user's GUI edit; it validates
            and sends (e.g. the server's PATCH /api/params logic).  An exception is shown in
            the GUI and the widget snaps back to the loop's value.
        set_human_hold: called with the held link angle, rad, while the handle is dragged and
            with ``None`` on release.
        refresh_hz: scene refresh rate, Hz.
        spring_twist_gain: drawn deflection / true deflection (1 draws the rotor mark at the
            true θ; the default makes ~1°/N·m deflections visible).
    """

    def __init__(self, client: LoopClient, *, host: str = "127.0.0.1", port: int,
                 set_params: Callable[[dict], None], set_human_hold: Callable[[float | None], None],
                 refresh_hz: float = 30.0, spring_twist_gain: float = SPRING_TWIST_GAIN) -> None:
        if not refresh_hz > 0:
            raise ValueError(f"refresh_hz must be > 0, got {refresh_hz!r}")
        self.client = client
        self.host = host
        self._requested_port = int(port)
        self._set_params = set_params
        self._set_human_hold = set_human_hold
        self.refresh_hz = float(refresh_hz)
        self.spring_twist_gain = float(spring_twist_gain)

        self.server: Any = None  # viser.ViserServer once started
        self.nodes: dict[str, Any] = {}  # scene handles by short name
        self.bindings: dict[str, list[_Binding]] = {}
        self.status_text: Any = None
        self.stats = ViewStats()
        self.last_error: str = ""
        #: (record seq, q in rad) of the last frame; None while the link node is being updated
        self.last_drawn: tuple[int, float] | None = None

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: dict[str, Any] = {}  # user edits not yet sent
        self._in_flight: set[str] = set()
        self._edited_at: dict[str, float] = {}  # name -> monotonic time of the last user edit
        self._pending_hold: Any = _UNSET
        self._drag_client: int | None = None  # client id of the current drag, None if none
        self._hold_rad: float | None = None  # what the view believes is held

        self._config: dict[str, Any] = {}
        self._status: dict[str, Any] = {}
        self._status_version = -1
        self._sent: dict[str, Any] = {}  # last values pushed to scene nodes, to skip repeats
        self._text_next = 0.0
        self._sync_scheduled = False

        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    @classmethod
    def for_hub(cls, hub: Any, *, port: int, **kwargs: Any) -> ViserView:
        """The view of ``hub``'s loop (a :class:`server.api.hub.Hub`) wired as ``sealab serve``
        wires it: a GUI edit is checked against :data:`PARAM_LIMITS`/:data:`CHOICES` as
        ``PATCH /api/params`` checks it (a browser's viser client does not clamp what it
        sends, and the loop accepts any valid configuration), then sent as
        ``hub.command({"op": "params", ...})``; a refusal is shown in the GUI.  A drag of the
        handle is sent as the simulator's ``human_hold`` command.  ``kwargs`` go to the
        constructor."""

        def set_params(updates: dict) -> None:
            errors = check_updates(updates)
            if errors:
                raise ValueError("; ".join(f"{k} {m}" for k, m in errors.items()))
            hub.command({"op": "params", "set": updates})

        def set_human_hold(q_rad: float | None) -> None:
            hub.command({"op": "sim", "action": "human_hold", "q_rad": q_rad})

        return cls(hub.client, port=port, set_params=set_params, set_human_hold=set_human_hold, **kwargs)

    # -- lifecycle ---------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The port viser is bound to (the requested one before :meth:`start`)."""
        return self.server.get_port() if self.server is not None else self._requested_port

    @property
    def running(self) -> bool:
        return self.server is not None and not self._stop.is_set()

    def start(self) -> ViserView:
        """Start viser, build the scene and GUI, start the refresh and command threads."""
        if self.server is not None:
            raise RuntimeError("ViserView already started")
        import viser

        self._stop.clear()
        self.server = viser.ViserServer(host=self.host, port=self._requested_port, label="SEA Lab",
                                        verbose=False)
        if self.server.get_port() != self._requested_port:
            warnings.warn(f"viser port {self._requested_port} was taken; bound {self.server.get_port()}",
                          RuntimeWarning, stacklevel=2)
        # no "share" button: it would open a public tunnel to the actuator's controls
        self.server.gui.configure_theme(show_share_button=False, control_width="medium")
        self._read_status(force=True)
        self._build_scene()
        self._build_gui()
        self.server.on_client_disconnect(self._on_client_disconnect)
        for target, name in ((self._refresh_loop, "viser-view-refresh"), (self._command_loop, "viser-view-cmd")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        """Stop the threads and viser's server; releases a hold the view set.  Idempotent."""
        if self.server is None:
            return
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()
        if self._hold_rad is not None:
            self._call_hold(None)
        server, self.server = self.server, None
        server.stop()

    def __enter__(self) -> ViserView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- scene -------------------------------------------------------------------------
    def _build_scene(self) -> None:
        sc = self.server.scene
        cam = self.server.initial_camera
        # the joint sits above the middle and the link's whole reach (0.3 m) in the upper
        # two thirds: the bottom right of a narrow view holds viser's GUI sheet
        cam.position = (0.25, -0.61, 0.24)
        cam.look_at = (0.06, -0.05, -0.10)
        sc.world_axes.visible = False
        n = self.nodes
        n["root"] = sc.add_frame("/sea", show_axes=False)
        n["base"] = sc.add_box("/sea/base", color=(120, 120, 130), dimensions=(0.06, 0.24, 0.02),
                               position=(0.0, -0.07, -0.09))
        n["post"] = sc.add_box("/sea/post", color=(120, 120, 130), dimensions=(0.02, 0.02, 0.08),
                               position=(0.0, -0.07, -0.05))
        # motor rotor: cylinder along Y (a cylinder's axis is its local Z; turn Z onto Y)
        n["motor_frame"] = sc.add_frame("/sea/motor", show_axes=False, position=(0.0, -0.14, 0.0))
        n["motor"] = sc.add_cylinder("/sea/motor/body", radius=0.045, height=0.06, color=(70, 90, 160),
                                     wxyz=(math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0))
        n["theta"] = sc.add_frame("/sea/motor/theta", show_axes=False, position=(0.0, 0.031, 0.0))
        n["theta_mark"] = sc.add_box("/sea/motor/theta/mark", color=(250, 250, 250),
                                     dimensions=(0.04, 0.004, 0.008), position=(0.02, 0.0, 0.0))
        n["shaft"] = sc.add_cylinder("/sea/shaft", radius=0.006, height=0.14, color=(160, 160, 160),
                                     position=(0.0, -0.07, 0.0),
                                     wxyz=(math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0))
        n["spring"] = sc.add_spline_catmull_rom("/sea/spring", points=_helix(0.0, 0.0, y0=-0.105, y1=-0.02,
                                                                              radius=0.025),
                                                color=_torque_colour(0.0), thickness=0.004)
        n["link"] = sc.add_frame("/sea/link", show_axes=False)
        n["hub"] = sc.add_cylinder("/sea/link/hub", radius=0.018, height=0.02, color=(200, 200, 205),
                                   wxyz=(math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0))
        n["bar"] = sc.add_box("/sea/link/bar", color=(210, 210, 215), dimensions=(LINK_LENGTH_M, 0.016, 0.012),
                              position=(LINK_LENGTH_M / 2, 0.0, 0.0))
        n["weight"] = sc.add_icosphere("/sea/link/weight", radius=0.025, color=(200, 60, 50),
                                       position=(LINK_LENGTH_M, 0.0, 0.0))
        n["wall"] = sc.add_frame("/sea/wall", show_axes=False, visible=False)
        n["wall_plate"] = sc.add_box("/sea/wall/plate", color=(150, 110, 80), dimensions=(0.26, 0.08, 0.006),
                                     position=(0.06 + 0.13, 0.0, 0.009))
        n["human_target"] = sc.add_frame("/sea/human_target", show_axes=False, visible=False)
        n["human_ghost"] = sc.add_icosphere("/sea/human_target/hand", radius=0.018, color=(240, 150, 200),
                                            opacity=0.6, position=(LINK_LENGTH_M, 0.02, 0.0))
        # the human: a rotation ring about the joint axis (active X and Z = the XZ-plane rotator)
        n["handle"] = sc.add_transform_controls("/sea/human_handle", scale=LINK_LENGTH_M * 1.1,
                                                active_axes=(True, False, True), disable_axes=True,
                                                disable_sliders=True, depth_test=False, opacity=0.8,
                                                position=(0.0, 0.03, 0.0))
        n["handle"].on_update(self._on_handle)

    def _set_node(self, key: str, attr: str, value: Any, tol: float = 1e-5) -> None:
        """Assign ``node.attr = value`` unless it equals what was last sent (within ``tol``)."""
        last = self._sent.get((key, attr), _UNSET)
        if last is not _UNSET:
            if isinstance(value, (bool, str)):
                if last == value:
                    return
            else:
                a, b = np.asarray(last, float), np.asarray(value, float)
                if a.shape == b.shape and np.allclose(a, b, atol=tol, rtol=0.0):
                    return
        self._sent[(key, attr)] = value
        setattr(self.nodes[key], attr, value)

    def _draw(self, rec: np.void) -> None:
        q = _finite_or(float(rec["q_true_rad"]), float(rec["q_rad"]))
        th = _finite_or(float(rec["theta_true_rad"]), float(rec["theta_rad"]))
        tau_s = _finite_or(float(rec["tau_s_Nm"]), float(rec["tau_s_true_Nm"]))
        if not (math.isfinite(q) and math.isfinite(th)):
            return
        tau_max = float(self._config.get("tau_max_Nm", 8.0)) or 8.0
        th_drawn = q + self.spring_twist_gain * (th - q)  # rotor mark and coil share the exaggeration
        with self.server.atomic():
            self.last_drawn = None  # a reader seeing the same tuple before and after has a matched pair
            self._set_node("link", "wxyz", _quat_about_joint(q))
            self.last_drawn = (int(rec["seq"]), q)
            self._set_node("theta", "wxyz", _quat_about_joint(th_drawn))
            self._set_node("spring", "points",
                           _helix(th_drawn, q, y0=-0.105, y1=-0.02, radius=0.025), tol=2e-4)
            colour = _torque_colour(abs(tau_s) / tau_max if math.isfinite(tau_s) else 0.0)
            self._set_node("spring", "color", colour)
            env = (self._status.get("sim") or {}).get("environment") or {}
            is_wall = env.get("type") == "wall"
            self._set_node("wall", "visible", is_wall)
            if is_wall:
                self._set_node("wall", "wxyz", _quat_about_joint(float(env.get("q_wall_rad", 0.0))))
                side = 1.0 if float(env.get("side", 1)) >= 0 else -1.0
                self._set_node("wall_plate", "position", (0.19, 0.0, side * 0.009))
            self._set_node("handle", "visible", self._status.get("sim") is not None)  # simulator only
            hold = self._hold_rad
            self._set_node("human_target", "visible", hold is not None)
            if hold is not None:
                self._set_node("human_target", "wxyz", _quat_about_joint(hold))
            elif self._drag_client is None:
                # follow the link so a new drag starts at the link
                self._set_node("handle", "wxyz", _quat_about_joint(q))

    def _read_status(self, force: bool = False) -> bool:
        """Re-read the loop's published status if its version changed; True if it did."""
        version = self.client.seg.status_version
        if not force and version == self._status_version:
            return False
        st = self.client.seg.read_status()
        if st is None:
            return False
        self._status_version = version
        self._status = st
        self._config = dict(st.get("config") or {})
        return True

    # -- GUI ---------------------------------------------------------------------------
    def _build_gui(self) -> None:
        """The gain GUI, laid out so that the actuator is in sight when the view opens.

        viser shows its control panel in one of two ways, by the width of its page: wider
        than 576 px (a tab of its own), a floating window, which starts minimized here (a
        title bar at the top right; a click opens it); narrower (the panel's embedded view),
        a sheet at the bottom right that viser always opens expanded and the server cannot
        minimize, so everything in it sits in one folder, :data:`GUI_FOLDER`, that starts
        collapsed: the sheet is then two rows high."""
        gui = self.server.gui
        main_panel = getattr(gui, "main_panel", None)  # viser >= 1.1 (pyproject allows older)
        if main_panel is not None:
            main_panel.minimize()  # replayed to every client that connects
        with gui.add_folder(GUI_FOLDER, expand_by_default=False):
            self.status_text = gui.add_markdown("*waiting for the loop…*")
            for i, (folder, names) in enumerate(GUI_PARAMS):
                with gui.add_folder(folder, expand_by_default=i == 0):
                    for name in names:
                        self._add_widgets(name)
            with gui.add_folder("Human (drag the ring)", expand_by_default=False):
                gui.add_markdown("Drag the ring around the joint to push the link (simulator); "
                                 "release to let go.")
                release = gui.add_button("Release hand")
                release.on_click(lambda _event: self._request_hold(None))

    def _add_widgets(self, name: str) -> None:
        gui = self.server.gui
        current = self._config.get(name)
        out: list[_Binding] = []
        if name in CHOICES:
            options = [str(o) for o in CHOICES[name]]
            init = str(current) if current is not None and str(current) in options else options[0]
            h = gui.add_dropdown(name.split(".", 1)[-1] + " law" if name.endswith("switching") else name,
                                 options, initial_value=init, hint=name)
            out.append(_Binding(name, "dropdown", h))
        else:
            lim = PARAM_LIMITS[name]
            init = float(current) if isinstance(current, (int, float)) else lim.min
            init = min(max(init, lim.min), lim.max)
            label = f"{lim.label} [{lim.unit}]" if lim.unit else lim.label
            h = gui.add_slider(label, min=float(lim.min), max=float(lim.max), step=float(lim.step),
                               initial_value=init, hint=name)
            out.append(_Binding(name, "slider", h))
            if lim.log:
                hn = gui.add_number(f"  {name.split('.')[-1]} (exact)", initial_value=init, min=float(lim.min),
                                    max=float(lim.max), step=float(lim.step), hint=name)
                out.append(_Binding(name, "number", hn))
        for b in out:
            b.handle.on_update(self._make_gui_callback(b))
        self.bindings[name] = out

    def _make_gui_callback(self, binding: _Binding) -> Callable[[Any], Any]:
        # async: viser awaits it on its event loop, in message order (sync callbacks go to a
        # thread pool and may run out of order, so a dragged slider could end on a stale value)
        async def on_update(event: Any) -> None:
            if event.client is None:  # our own assignment (loop → GUI): never echo it back
                return
            self._on_user_edit(binding, binding.handle.value)

        return on_update

    def _on_user_edit(self, binding: _Binding, value: Any) -> None:
        """A user changed ``binding``'s widget to ``value``: queue it for ``set_params``."""
        name = binding.name
        if binding.kind == "dropdown":
            choices = CHOICES[name]
            value = next((c for c in choices if str(c) == value), value)
        else:
            value = float(value)
        with self._wake:
            self._pending[name] = value
            self._edited_at[name] = time.monotonic()
            self._wake.notify_all()
        for other in self.bindings.get(name, ()):  # mirror into the sibling widget (no echo)
            if other is not binding:
                other.handle.value = value if other.kind == "dropdown" else float(value)

    def _schedule_sync(self) -> None:
        """Run :meth:`_sync_widgets` on viser's event loop, where incoming GUI updates and
        their (async) callbacks run: a browser's value and our "being edited" mark then
        land together, so the sync can never see the one without the other and fight a drag."""
        if self._sync_scheduled:
            return
        self._sync_scheduled = True

        def run() -> None:
            self._sync_scheduled = False
            try:
                self._sync_widgets()
            except Exception as exc:  # noqa: BLE001 - shown in the GUI text
                self.stats.errors += 1
                self.last_error = f"view: {exc!r}"

        self.server.get_event_loop().call_soon_threadsafe(run)

    def _sync_widgets(self) -> None:
        """Write the loop's config into widgets that differ, except ones a user is editing."""
        now = time.monotonic()
        with self._lock:
            busy = set(self._pending) | self._in_flight
            busy |= {n for n, t in self._edited_at.items() if now - t < EDIT_HOLD_S}
        for name, binds in self.bindings.items():
            if name in busy or name not in self._config:
                continue
            value = self._config[name]
            for b in binds:
                want = str(value) if b.kind == "dropdown" else float(value)
                if b.handle.value != want:
                    b.handle.value = want  # fires callbacks with event.client None: ignored

    def _update_text(self, rec: np.void) -> None:
        now = time.monotonic()
        if now < self._text_next:
            return
        self._text_next = now + 1.0 / TEXT_RATE_HZ
        mode = self._status.get("mode") or _MODE_NAMES.get(int(rec["mode"]), str(int(rec["mode"])))
        fault = int(rec["fault"])
        names = self._status.get("fault_names") or []
        reason = self._status.get("fault_reason", "")
        fault_s = "none" if fault == 0 else f"**{', '.join(names) or hex(fault)}** {reason}"
        tau_s = _finite_or(float(rec["tau_s_Nm"]), float(rec["tau_s_true_Nm"]))
        q = _finite_or(float(rec["q_true_rad"]), float(rec["q_rad"]))
        lines = [f"mode **{mode}** · fault {fault_s}",
                 f"τ_s = {tau_s:+.3f} N·m · q = {q:+.3f} rad · t = {float(rec['t_s']):.1f} s"]
        if self._hold_rad is not None:
            lines.append(f"hand held at {self._hold_rad:+.3f} rad")
        if not self.client.alive(0.5):
            lines.append("**control process not responding**")
        if self.last_error:
            lines.append(f"last change refused: {self.last_error}")
        text = "  \n".join(lines)
        if self.status_text.content != text:
            self.status_text.content = text

    # -- human handle ------------------------------------------------------------------
    async def _on_handle(self, event: Any) -> None:
        """Transform-control events, awaited in order on viser's loop (never blocks: it only
        queues the hold for the command thread)."""
        phase = getattr(event, "phase", "update")
        if phase == "end":
            with self._lock:
                self._drag_client = None
            self._request_hold(None)
            return
        angle = _angle_about_joint(event.target.wxyz)
        with self._lock:
            self._drag_client = event.client_id if event.client_id is not None else -1
        self._request_hold(max(-math.pi, min(math.pi, angle)))

    def _on_client_disconnect(self, client: Any) -> None:
        with self._lock:
            dragging = self._drag_client is not None and self._drag_client == client.client_id
            if dragging:
                self._drag_client = None
        if dragging:
            self._request_hold(None)

    def _request_hold(self, angle_rad: float | None) -> None:
        with self._wake:
            self._pending_hold = angle_rad
            self._hold_rad = angle_rad
            self._wake.notify_all()

    # -- threads -----------------------------------------------------------------------
    def _call_hold(self, value: float | None) -> None:
        try:
            self._set_human_hold(value)
        except Exception as exc:  # noqa: BLE001 - shown in the GUI, the view keeps running
            self.last_error = f"human hold: {exc}"

    def _command_loop(self) -> None:
        """Send pending holds and params (newest values only), one call at a time."""
        while not self._stop.is_set():
            with self._wake:
                while not self._pending and self._pending_hold is _UNSET and not self._stop.is_set():
                    self._wake.wait(0.5)
                if self._stop.is_set():
                    return
                hold, self._pending_hold = self._pending_hold, _UNSET
                updates, self._pending = self._pending, {}
                self._in_flight = set(updates)
            if hold is not _UNSET:
                self._call_hold(hold)
            if updates:
                try:
                    self._set_params(dict(updates))
                    self.last_error = ""
                except Exception as exc:  # noqa: BLE001 - shown in the GUI; widgets snap back
                    self.last_error = f"{', '.join(updates)}: {exc}"
                    with self._lock:  # let _sync_widgets snap them back to the loop's value
                        for n in updates:
                            self._edited_at.pop(n, None)
            with self._lock:
                self._in_flight = set()

    def _refresh_loop(self) -> None:
        period = 1.0 / self.refresh_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            t0, c0 = time.monotonic(), time.thread_time()
            try:
                self._read_status()
                self._schedule_sync()
                # nobody watching, nothing drawn: the scene's updates cost an idle server 3-5 % of a
                # core; a client that connects gets the scene as last drawn, then the next frame
                rec = self.client.latest() if self.server.get_clients() else None
                if rec is not None:
                    self._draw(rec)
                    self._update_text(rec)
                    self.stats.drawn += 1
                self.stats.frames += 1
            except Exception as exc:  # noqa: BLE001 - a bad frame must not kill the view
                self.stats.errors += 1
                self.last_error = f"view: {exc!r}"
            self.stats.cpu_s += time.thread_time() - c0
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (e.g. suspended): do not try to catch up
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(delay, 0.0))
            self.stats.wall_s += time.monotonic() - t0
