"""``sealab emulated-device``: an emulated motor driver as a process of its own, on a bus
between processes (python-can's ``sealab-tcp`` loopback interface by default).

The SEA-protocol device (default), so that killing the control process leaves the device — and
its watchdog — running::

    sealab emulated-device --channel 127.0.0.1:29536 --listen
    sealab control --backend can --can-interface sealab-tcp --can-channel 127.0.0.1:29536

``--driver moteus|odrive --control``: an emulated third-party driver serving the host that
started it (the ``moteus-emulated`` / ``odrive-emulated`` backends do; see
:mod:`hardware.driver_process`).
"""

from __future__ import annotations

import argparse

from server.cli.options import positive_float

__all__ = ["cmd_device", "configure"]


def cmd_device(args: argparse.Namespace) -> int:
    """Run :func:`hardware.emulated_device.run_device_process` (or, with ``--driver``,
    :func:`hardware.driver_process.run_driver_process`) with the parsed options."""
    cpu = None if args.cpu < 0 else args.cpu
    if args.driver is not None:
        if not args.control:
            args.parser.error("--driver needs --control: the emulated driver is configured by the backend that "
                              "starts it (--backend moteus-emulated / odrive-emulated)")
        from hardware.driver_process import run_driver_process

        return run_driver_process(args.driver, rt_priority=args.rt_priority, cpu=cpu)
    if args.control:
        args.parser.error("--control needs --driver")
    if args.channel is None:
        args.parser.error("the following arguments are required: --channel")
    from hardware.emulated_device import run_device_process

    try:
        return run_device_process(interface=args.interface, channel=args.channel, listen=args.listen,
                                  bitrate=args.bitrate, tick_rate_hz=args.tick_rate,
                                  status_interval_s=args.status_interval, rt_priority=args.rt_priority, cpu=cpu)
    except ValueError as exc:
        args.parser.error(str(exc))
    return 0  # pragma: no cover - parser.error exits


def configure(name: str, p: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``sealab emulated-device``."""
    p.add_argument("--interface", default="sealab-tcp", help="python-can interface (default sealab-tcp)")
    p.add_argument("--channel", help="its channel, e.g. 127.0.0.1:29536 for sealab-tcp (required without "
                                     "--driver; with --listen, port 0 binds a free one, which the first status "
                                     "line gives)")
    p.add_argument("--listen", action="store_true", help="accept the host's connection (sealab-tcp)")
    p.add_argument("--driver", choices=("moteus", "odrive"),
                   help="an emulated third-party driver instead of the SEA-protocol device (with --control)")
    p.add_argument("--control", action="store_true",
                   help="with --driver: serve the backend that started this process on a control connection "
                        "(its key in SEALAB_DEVICE_AUTHKEY)")
    p.add_argument("--bitrate", type=int, default=1_000_000, metavar="BIT_S",
                   help="bit rate of the frame timing, bit/s (default 1000000)")
    p.add_argument("--tick-rate", type=positive_float, default=2000.0, metavar="HZ",
                   help="the plant advances one 1/HZ tick per command (default 2000)")
    p.add_argument("--status-interval", type=positive_float, default=0.005, metavar="S",
                   help="s between the JSON status lines on stdout (default 0.005)")
    p.add_argument("--rt-priority", type=int, default=70,
                   help="SCHED_FIFO priority where permitted (firmware is real-time; default 70)")
    p.add_argument("--cpu", type=int, default=0,
                   help="CPU to run on (default 0: the control loop takes the last one; -1: any)")
    p.set_defaults(func=cmd_device, parser=p)
