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
    from .model.loop import loop_report, solved_pilot
    from .model.pilot import nominal_pilot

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


def _progress(label):
    import time

    t0 = time.perf_counter()

    def cb(done, total):
        el = time.perf_counter() - t0
        rate = done / el if el > 0 else 0.0
        left = (total - done) / rate if rate > 0 else float("nan")
        print(f"  {label}: {done}/{total} seeds, {el:.1f} s elapsed, ~{left:.0f} s left", file=sys.stderr, flush=True)

    return cb


def cmd_simulate(args) -> int:
    from pathlib import Path

    import numpy as np

    from .config import config_to_dict, load_config
    from .studies.engine import simulate
    from .estimate.stability import combined_status, linear_verdict, simulated_verdict
    from .studies.table3 import versions

    cfg = load_config(args.config)
    from dataclasses import replace

    if args.no_noise:
        cfg = replace(cfg, noise=False)
    if args.no_cues:
        cfg = replace(cfg, cues=False)
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = np.arange(args.seeds)
    r = simulate([cfg], seeds, records=args.records, dtype=args.dtype, progress=_progress(cfg.name))
    lin = linear_verdict(r.models[0])
    sv = simulated_verdict(r.alive[0], r.env[0], cfg)
    ok = r.alive[0] & ~sv["diverged"]
    summ = {
        "config": config_to_dict(cfg), "seeds": seeds.tolist(), "dtype": args.dtype,
        "linear": lin, "unstable_fraction": sv["unstable_fraction"],
        "status": combined_status(lin["stable"], sv["unstable_fraction"]),
        "diverged_seeds": seeds[sv["diverged"]].tolist(),
        "rms_error_ft": {"y": float(r.rms_err[0, ok, 0].mean()) if ok.any() else None,
                         "h": float(r.rms_err[0, ok, 1].mean()) if ok.any() else None},
        "max_error_ft": {"y": float(r.max_err[0, ok, 0].max()) if ok.any() else None,
                         "h": float(r.max_err[0, ok, 1].max()) if ok.any() else None},
        "command_shift_s": list(r.commands.shift), "timing": r.timing, "versions": versions(),
    }
    (out / "summary.json").write_text(json.dumps(summ, indent=1, default=float))
    if args.records:
        rec = r.records
        c = r.commands
        B = seeds.size
        tile = lambda a: np.broadcast_to(np.asarray(a), (B, a.size)).copy()
        np.savez(out / "records.npz", time=rec["time"], y=rec["y"][0], h=rec["h"][0], y_des=tile(c.y_des),
                 h_des=tile(c.h_des), y_c=tile(c.y_c), h_c=tile(c.h_c), phi=rec["phi"][0], phi_c=rec["phi_c"][0],
                 hdot_c=rec["hdot_c"][0], delta_A=rec["delta_A"][0], delta_C=rec["delta_C"][0],
                 u_m_roll=rec["u_m_roll"][0], u_m_heave=rec["u_m_heave"][0])
    print(f"{cfg.name}: status {summ['status']} (linear stable: {lin['stable']}, unstable fraction "
          f"{sv['unstable_fraction']:.2f}); RMS tracking error y {summ['rms_error_ft']['y']}, h {summ['rms_error_ft']['h']} ft")
    print(f"wrote {out / 'summary.json'}" + (f" and {out / 'records.npz'}" if args.records else ""))
    return 0


def cmd_reproduce(args) -> int:
    from pathlib import Path

    from .plots.figures import nominal_records, table3_figures
    from .studies.table3 import format_table3, run_table3, write_table3

    out = Path(args.out)
    print(f"jaxfid reproduce: Table 3, {args.seeds} seeds per configuration, {args.dtype}; writing to {out}", flush=True)
    from .config import TABLE3, table3_config
    from .studies.engine import memory_note

    overrides = {} if args.duration is None else {"duration": float(args.duration)}
    print(memory_note(len(TABLE3) + 1, args.seeds, table3_config("nominal", **overrides).steps, dtype=args.dtype,
                      chunk=args.chunk), flush=True)
    res = run_table3(args.seeds, dtype=args.dtype, chunk=args.chunk, cache_dir=out / ".chunks", overrides=overrides,
                     progress=_progress("table 3 (14 configurations + independent nominal)"))
    paths = write_table3(res, out)
    if not args.no_figures:
        paths += table3_figures(res, nominal_records(), out / "figures")
    print(format_table3(res))
    print(f"wall time {res['timing']['wall_s']:.1f} s")
    for p in paths:
        print(f"wrote {p}")
    return 0


def cmd_figures(args) -> int:
    from .plots.figures import make_all

    paths = make_all(args.out, seeds=args.seeds, quick=args.quick, progress=_progress("figures"))
    for p in paths:
        print(f"wrote {p}")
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
    p = sub.add_parser("simulate", help="simulate one configuration over a seed ensemble")
    p.add_argument("--config", required=True, help="Table 3 name (nominal, 1..13) or a TOML file")
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--out", required=True)
    p.add_argument("--no-noise", action="store_true", help="keep the holds, set dvar to 0")
    p.add_argument("--no-cues", action="store_true", help="remove the visual cue models entirely")
    p.add_argument("--records", action="store_true", help="also write records.npz (full time histories)")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--devices", type=int, default=None, help="shard seeds over N host devices (default: one per core)")
    p.set_defaults(func=cmd_simulate)
    from .studies.table3 import DEFAULT_SEEDS

    p = sub.add_parser("reproduce", help="Table 3 reproduction (the main job)")
    p.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, help=f"seeds per configuration (default {DEFAULT_SEEDS})")
    p.add_argument("--out", default="results/table3")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--chunk", type=int, default=None, help="seeds per chunk (checkpointed in OUT/.chunks)")
    p.add_argument("--duration", type=float, default=None,
                   help="run length, s, for every configuration (default: SimConfig's, 60 s after the lead-in)")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--devices", type=int, default=None, help="shard seeds over N host devices (default: one per core)")
    p.set_defaults(func=cmd_reproduce)
    p = sub.add_parser("figures", help="regenerate every figure of the project")
    p.add_argument("--out", default="figures")
    p.add_argument("--seeds", type=int, default=32)
    p.add_argument("--quick", action="store_true", help="small seed counts (CI smoke test)")
    p.set_defaults(func=cmd_figures)
    from .studies.calibrate import register_cli as _register_calibrate
    _register_calibrate(sub)
    from .studies.sweep import register_cli as _register_sweep
    _register_sweep(sub)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        from .runtime import configure, configured

        if configured() is None:  # before jax starts: XLA flags and host devices (--devices, default one per core)
            configure(devices=getattr(args, "devices", None))
        return int(args.func(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        print(f"jaxfid {args.cmd}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
