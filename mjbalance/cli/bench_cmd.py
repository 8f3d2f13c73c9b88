"""``mjbalance bench``: closed-loop batch vs open-loop rollout vs a plain Python loop (and, with --optimize, the
optimizer's cost per table entry; with --online, the online controller's against the oracle's; with --report,
the wall time of ``mjbalance table1``, ``mjbalance report --quick`` and ``mjbalance report``)."""

from __future__ import annotations

import argparse

from mjbalance.bench.simulation import BenchConfig, run_bench
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import positive_float
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark the batched closed loop (prints JSON with --json)")
    p.add_argument("--cases", type=int, default=BenchConfig.n_cases, help="simulations per batch (default 256)")
    p.add_argument("--threads", type=int, default=BenchConfig.nthread, help="MuJoCo threads (default 2)")
    p.add_argument("--horizon", type=positive_float, default=BenchConfig.horizon_s, help="seconds per case")
    p.add_argument("--optimize", action="store_true", help="also time one optimized table entry per model")
    p.add_argument(
        "--online", action="store_true", help="also time the online controller against the oracle (two_link, 8 cases)"
    )
    p.add_argument(
        "--report",
        action="store_true",
        help="only time table1, report --quick and report (minutes; on an otherwise idle machine)",
    )
    p.add_argument("--no-full", action="store_true", help="with --report: leave out the full report")
    p.add_argument(
        "--table1-full",
        action="store_true",
        help="with --report: also time Table 1 with every row searched again (table1 --full; minutes)",
    )
    p.add_argument(
        "--bounds",
        action="store_true",
        help="only time one bound NLP solve per model (one start, one core)",
    )
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    if args.cases < 1 or args.threads < 1:
        raise MjBalanceError(f"--cases and --threads must be >= 1, got {args.cases} and {args.threads}")
    if args.bounds:
        from mjbalance.bench.bounds import bench_bounds

        doc = bench_bounds()
        text = ", ".join(
            f"{m}: {r['seconds']:.1f} s (CPU {r['cpu_seconds']:.1f} s, {r['iterations']} iterations, "
            f"build {r['build_s']:.1f} s, CPU {r.get('build_cpu_s', float('nan')):.1f} s)"
            for m, r in doc["models"].items()
        )
        return doc, text
    if args.report:
        from mjbalance.bench.report import bench_report

        doc = bench_report(full=not args.no_full, table1_full=args.table1_full)
        text = f"{doc['cores']} cores: " + ", ".join(
            f"{k.removesuffix('_s')} {doc[k]:.0f} s (CPU {doc[k.removesuffix('_s') + '_cpu_s']:.0f} s, load "
            f"{doc[k.removesuffix('_s') + '_load'][0]:.1f})"
            for k in ("table1_s", "table1_full_s", "report_quick_s", "report_s")
            if k in doc
        )
        return doc, text
    result = run_bench(BenchConfig(n_cases=args.cases, nthread=args.threads, horizon_s=args.horizon))
    text = (
        f"closed loop {result['closed_loop_steps_per_s']:.3g} steps/s, open loop {result['open_loop_steps_per_s']:.3g},"
        f" naive {result['naive_steps_per_s']:.3g}: ratio to open loop {result['ratio_to_open_loop']:.3f}"
        f" (target >= 0.95), speed-up over naive {result['speedup_over_naive']:.2f} (target >= 3)"
    )
    if args.optimize:
        from mjbalance.bench.optimize import bench_optimize

        result["optimize"] = bench_optimize()
        text += "\noptimize: " + ", ".join(f"{k}: {v}" for k, v in result["optimize"].items() if k != "exact_vs_slsqp")
        x = result["optimize"]["exact_vs_slsqp"]
        text += (
            f"\n{x['model']} {x['foot']} {x['push']} entry: exact {x['exact']['seconds']} s (build "
            f"{x['exact']['build_s']} s, cost {x['exact']['cost']:.4g}), shooting {x['shooting']['seconds']} s "
            f"(cost {x['shooting']['cost']:.4g}), slsqp {x['slsqp']['seconds']} s (cost {x['slsqp']['cost']:.4g})"
        )
    if args.online:
        from mjbalance.bench.online import bench_control_step, bench_online

        result["online"] = o = bench_online()
        text += (
            f"\nonline: {o['online_s_per_case_second']:.3g} s per case-second, oracle "
            f"{o['oracle_s_per_case_second']:.3g} ({o['online_to_oracle']:.1f}x), "
            f"{o['predictions_per_case']:.1f} predictions per case"
        )
        result["online_step"] = s = bench_control_step()
        for name, x in s["policies"].items():
            text += (
                f"\nonline {name} policy, {s['model']} {s['push']}: {x['mean_ms']:.2f} ms mean, {x['p99_ms']:.2f} ms "
                f"p99 per control step ({x['steps']} steps, {'fell' if x['failed'] else 'balanced'})"
            )
    return result, text
