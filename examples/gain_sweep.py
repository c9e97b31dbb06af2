"""A gain sweep through the REST API: run fig4b at several switching gains ρ on the live
loop, record each run, and print a table of the metrics.

    bash scripts/start.sh &                      # the dashboard (simulator), in another shell
    .venv/bin/python examples/gain_sweep.py      # → table; recordings stay in recordings/

Options: --url (default http://127.0.0.1:8000), --rho (comma list), --duration (s per run).
"""

from __future__ import annotations

import argparse
import sys

import httpx


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--preset", default="fig4b")
    p.add_argument("--rho", default="0.005,0.01,0.02,0.04,0.08", help="ρ_P values, N·m")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per run")
    p.add_argument("--token", default=None, help="API token, if the server needs one")
    args = p.parse_args()
    headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
    rows = []
    with httpx.Client(base_url=args.url, headers=headers, timeout=args.duration + 120) as api:
        for rho in (float(x) for x in args.rho.split(",")):
            r = api.post("/api/experiments", json={"preset": args.preset, "settings": {"rho": rho},
                                                   "duration_s": args.duration, "name": f"{args.preset}-rho-{rho:g}"})
            if r.status_code != 200:
                print(f"rho={rho:g}: {r.status_code} {r.text}", file=sys.stderr)
                return 1
            run = r.json()
            if run["state"] != "done":
                print(f"rho={rho:g}: {run['state']}: {run['error']}", file=sys.stderr)
                return 1
            rows.append((rho, run["metrics"], run["recording"]))
            print(f"  ran ρ = {rho:g} N·m → {run['recording']}", file=sys.stderr)
    def fmt(v: float | None, width: int) -> str:
        return f"{v:{width}.5g}" if v is not None else "-".rjust(width)

    print(f"{'rho_Nm':>8} {'rms_error_rad':>14} {'rms_window_rad':>15} {'hf_torque_Nm':>13} {'peak_Nm':>8}  recording")
    for rho, m, rec in rows:
        print(f"{rho:8.3g} {fmt(m['rms_error'], 14)} {fmt(m['rms_error_window'], 15)} {fmt(m['hf_torque_rms'], 13)} "
              f"{fmt(m['peak_torque'], 8)}  {rec}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
