"""``sealab emulated-device``: the emulated SEA motor driver as a process of its own, on a
bus between processes (python-can's ``sealab-tcp`` loopback interface by default), so that
killing the control process leaves the device — and its watchdog — running::

    sealab emulated-device --channel 127.0.0.1:29536 --listen
    sealab control --backend can --can-interface sealab-tcp --can-channel 127.0.0.1:29536
"""

from __future__ import annotations

import argparse

from server.cli.options import positive_float

__all__ = ["cmd_device", "configure"]


def cmd_device(args: argparse.Namespace) -> int:
    """Run :func:`hardware.emulated_device.run_device_process` with the parsed options."""
    from hardware.emulated_device import run_device_process

    try:
        return run_device_process(interface=args.interface, channel=args.channel, listen=args.listen,
                                  bitrate=args.bitrate, tick_rate_hz=args.tick_rate,
                                  status_interval_s=args.status_interval, rt_priority=args.rt_priority,
                                  cpu=None if args.cpu < 0 else args.cpu)
    except ValueError as exc:
        args.parser.error(str(exc))
    return 0  # pragma: no cover - parser.error exits


def configure(name: str, p: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``sealab emulated-device``."""
    p.add_argument("--interface", default="sealab-tcp", help="python-can interface (default sealab-tcp)")
    p.add_argument("--channel", required=True, help="its channel, e.g. 127.0.0.1:29536 for sealab-tcp")
    p.add_argument("--listen", action="store_true", help="accept the host's connection (sealab-tcp)")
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
