"""The ``jaxfid`` command line."""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["main"]


def _fmt(x, nd=3):
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "NO"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def format_loop_report(rep: dict) -> str:
    lines = [
        f"{'motion':8s} {'loop':6s} {'K_PF':>8s} {'w_c rad/s':>10s} {'PM deg':>8s} {'GM dB':>8s} {'stable':>7s}  all 0 dB crossings (rad/s)",
    ]
    for m, loops in rep.items():
        for lp, e in loops.items():
            cr = ", ".join(f"{c:.3f}" for c in e["crossings_rad_s"])
            lines.append(
                f"{m:8s} {lp:6s} {_fmt(e.get('K_PF'), 4):>8s} {_fmt(e['crossover_rad_s']):>10s} "
                f"{_fmt(e['phase_margin_deg'], 1):>8s} {_fmt(e['gain_margin_db'], 2):>8s} {_fmt(e['stable']):>7s}  {cr}"
            )
    return "\n".join(lines)


def cmd_loops(args) -> int:
    from .loop import loop_report, solved_pilot
    from .pilot import nominal_pilot

    pilot = solved_pilot(nominal_pilot(args.heave_yfs))
    rep = loop_report(pilot, del_m=args.del_m, del_v=args.del_v)
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print(f"Loop design report (heave Y_FS reading: {args.heave_yfs}; pilot frozen at nominal; "
              f"del_m={args.del_m} s, del_v={args.del_v} s; delays exact, cues off)")
        print("inner loops: single axis, outer loops open; outer loops: broken at phi_c / hdot_c, "
              "everything else closed; 'stable' for outer loops is the whole multiaxis loop")
        print(format_loop_report(rep))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="jaxfid", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("loops", help="pilot-loop design report (K_PF, crossovers, margins, stability)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--heave-yfs", choices=("first_order", "literal"), default="first_order",
                   help="reading of Table 2's heave force-feel entry [R]")
    p.add_argument("--del-m", type=float, default=0.0, help="motion delay del_m, s")
    p.add_argument("--del-v", type=float, default=0.0, help="visual delay del_v, s")
    p.set_defaults(func=cmd_loops)
    from .calibrate import register_cli as _register_calibrate
    _register_calibrate(sub)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        print(f"jaxfid {args.cmd}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
