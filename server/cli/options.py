"""Option groups shared by the subcommands: the segment name, the tick rate, and the
backend with every registered backend's own options.

The backend options come from the registry (:data:`hardware.BACKENDS`): each backend class
declares its options as data (:attr:`hardware.Backend.options`); this module turns them into
arguments without knowing any backend.  A flag declared by several backends (``--can-channel``
by ``can`` and ``can-emulated``) is one argument; an option given to a backend that does not
declare it is refused, naming both.

Declaring every backend's flags imports every backend's module (python-can, cantools, moteus:
0.2 s of a start).  :func:`backend_flags_of` limits the declaration to the backend a command
line names; :func:`server.cli.main` parses with that and falls back to every backend's flags
only when something is left over (a flag of another backend, whose error then names it).
"""

from __future__ import annotations

import argparse
import contextlib
import contextvars
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from hardware import BACKENDS, BackendInitError, BackendOption, BackendOptionError, backend_class
from hardware.base import json_object
from server.settings import DEFAULT_TICK_RATE_HZ, shm_name

__all__ = ["add_backend_arguments", "add_rate_argument", "add_shm_argument", "backend_flags_of",
           "backend_named_in", "backend_option_error", "backend_options", "positive_float"]

_ONLY: contextvars.ContextVar[str | None] = contextvars.ContextVar("sealab_backend_flags_of", default=None)


@contextlib.contextmanager
def backend_flags_of(backend: str | None) -> Iterator[None]:
    """Within it, :func:`add_backend_arguments` declares the flags of ``backend`` only (and
    imports only its module); ``None``: of every backend (the default)."""
    token = _ONLY.set(backend if backend in BACKENDS else None)
    try:
        yield
    finally:
        _ONLY.reset(token)


def backend_named_in(argv: Sequence[str]) -> str | None:
    """The backend a command line asks for by ``--backend NAME`` or ``--backend=NAME`` (``sim``
    when it names none), or None when it asks for help (which lists every backend's options).
    Only a guess to declare fewer flags: the parse itself decides."""
    backend = "sim"
    for i, a in enumerate(argv):
        if a == "--":
            break
        if a in ("-h", "--help"):
            return None
        if a == "--backend" and i + 1 < len(argv):
            backend = argv[i + 1]
        elif a.startswith("--backend="):
            backend = a.split("=", 1)[1]
    return backend


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def _json_object(text: str) -> dict[str, Any]:
    try:
        return json_object(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_shm_argument(p: argparse.ArgumentParser, *, help: str = "shared-memory segment name") -> None:
    """``--shm NAME``, default ``SEALAB_SHM`` (or ``sealab``)."""
    p.add_argument("--shm", default=shm_name(), metavar="NAME",
                   help=f"{help} (default: $SEALAB_SHM or sealab; now {shm_name()!r})")


def add_rate_argument(p: argparse.ArgumentParser, *, help: str = "control tick rate, Hz") -> None:
    """``--rate HZ``, default the project's tick rate (2000 Hz)."""
    p.add_argument("--rate", type=positive_float, default=DEFAULT_TICK_RATE_HZ, metavar="HZ",
                   help=f"{help} (default {DEFAULT_TICK_RATE_HZ:g})")


@dataclass
class _Flag:
    """One command-line flag and the backends that declare it."""

    dest: str
    options: dict[str, BackendOption]  # backend name -> its declaration


def _fmt_default(v: Any) -> str:
    if v is None:
        return "not set"
    if isinstance(v, bool):
        return "on" if v else "off"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _parse_with(opt: BackendOption) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            return opt.parse(text)
        except BackendOptionError as exc:  # argparse prefixes "argument --flag: "
            msg = str(exc)
            raise argparse.ArgumentTypeError(msg.split(": ", 1)[1] if msg.startswith(opt.flag + ": ") else msg) \
                from None

    parse.__name__ = opt.type_name
    return parse


def _declared() -> dict[str, tuple[BackendOption, ...]]:
    """Backend name -> its options, for every registered backend whose module imports (or for
    the one :func:`backend_flags_of` names)."""
    out: dict[str, tuple[BackendOption, ...]] = {}
    only = _ONLY.get()
    for name in BACKENDS if only is None else (only,):
        try:
            out[name] = tuple(backend_class(name).options)
        except BackendInitError:
            out[name] = ()  # e.g. python-can missing: the backend stays selectable, and says why
    return out


def add_backend_arguments(p: argparse.ArgumentParser) -> None:
    """``--backend NAME``, ``--backend-options JSON`` and one argument per backend option
    (in groups by the backends that take it; within :func:`backend_flags_of`, of that backend
    only); :func:`backend_options` collects them."""
    p.add_argument("--backend", default="sim", choices=list(BACKENDS), help="the actuator backend (default sim)")
    p.add_argument("--backend-options", type=_json_object, default=None, metavar="JSON",
                   help="JSON object of backend constructor options (the flags below take precedence)")
    flags: dict[str, _Flag] = {}
    for name, options in _declared().items():
        for opt in options:
            f = flags.setdefault(opt.flag, _Flag("backend_opt_" + opt.flag[2:].replace("-", "_"), {}))
            first = next(iter(f.options.values()), None)
            if first is not None and first.type is not opt.type:
                raise TypeError(f"backend option {opt.flag}: {name} declares type {opt.type_name}, "
                                f"{next(iter(f.options))} {first.type_name}")
            f.options[name] = opt
    groups: dict[tuple[str, ...], argparse._ArgumentGroup] = {}
    for flag, f in flags.items():
        owners = tuple(f.options)
        if owners not in groups:
            title = " and ".join(owners)
            groups[owners] = p.add_argument_group(f"options of the {title} backend{'s' if len(owners) > 1 else ''}")
        opt = next(iter(f.options.values()))
        defaults = {b: o.default for b, o in f.options.items()}
        if len(set(map(repr, defaults.values()))) == 1:
            shown = "" if opt.default is None else f" (default {_fmt_default(opt.default)})"
        else:
            shown = " (default " + ", ".join(f"{b}: {_fmt_default(v)}" for b, v in defaults.items()) + ")"
        choices = f" {{{','.join(map(str, opt.choices))}}}" if opt.choices else ""
        kwargs: dict[str, Any] = {"dest": f.dest, "default": None, "help": opt.help + shown}
        if opt.type is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        else:
            kwargs["type"] = _parse_with(opt)
            kwargs["metavar"] = opt.metavar or (choices.strip() if choices else opt.type_name.upper())
        groups[owners].add_argument(flag, **kwargs)
    p.set_defaults(backend_flags=flags)


def backend_options(args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict[str, Any]:
    """The chosen backend's options (constructor keywords → values) from ``--backend-options``
    and the backend flags given; an option of another backend exits with a usage error (2)."""
    chosen = args.backend
    opts: dict[str, Any] = dict(args.backend_options or {})
    for flag, f in args.backend_flags.items():
        value = getattr(args, f.dest)
        if value is None:
            continue
        opt = f.options.get(chosen)
        if opt is None:
            owners = " and ".join(f.options)
            parser.error(f"argument {flag}: an option of the {owners} backend{'s' if len(f.options) > 1 else ''}, "
                         f"not of --backend {chosen}")
        opts[opt.name] = value
    return opts


def backend_option_error(parser: argparse.ArgumentParser, exc: BackendInitError) -> None:
    """Exit with a usage error (2) for a backend that could not be built from its options,
    naming the option as argparse names its own (``argument --can-node-id: ...``)."""
    msg = str(exc)
    option = getattr(exc, "option", None)
    if option and option.startswith("--") and msg.startswith(option + ": "):
        parser.error(f"argument {msg}")
    if option and not option.startswith("--"):
        parser.error(f"argument --backend-options: {msg}")
    parser.error(msg)
