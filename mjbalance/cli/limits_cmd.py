"""``mjbalance limits``: the physical bound of one row (exact for one_link, the bound NLP's optimum otherwise), or
every shipped row (``--all``)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from mjbalance import constants as C
from mjbalance.analysis.bounds.cache import METHODS, compute_rows, viability_bound
from mjbalance.analysis.bounds.exact import KINDS
from mjbalance.analysis.bounds.nlp import STARTS
from mjbalance.analysis.bounds.rows import ROW_NLP, RowKey, shipped_rows
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import direction, model_from_args
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("limits", help="physical bound: the largest push physics lets the body recover")
    p.add_argument("--model", default=None, help=f"one of {', '.join(C.MODEL_NAMES)} (required without --all)")
    p.add_argument("--foot", default="pinned", help="pinned (default) or contact")
    p.add_argument("--foot-length", type=float, default=None, help="sole length, m (default 0.24)")
    p.add_argument("--heel-length", type=float, default=None, help="ankle to heel, m (default: half the sole)")
    p.add_argument("--kind", default=None, help="impulse (0.1 s, N.s) or constant (N) (required without --all)")
    p.add_argument("--site", default="head", help="push site (head, chest, hip, knee) or BODY+HEIGHT")
    p.add_argument("--direction", type=direction, default=1, help="+ (toward +x, default) or -")
    p.add_argument("--method", default="auto", help="auto (exact for one_link, nlp otherwise), exact, nlp")
    p.add_argument("--horizon", type=float, default=ROW_NLP.horizon_s, help="NLP horizon, s (default 3)")
    p.add_argument("--no-cache", action="store_true", help="compute the bound without reading or writing the cache")
    p.add_argument("--refresh", action="store_true", help="compute the bound again and replace the cached one")
    p.add_argument("--all", action="store_true", help="every shipped row (two_link to four_link, head and chest)")
    p.add_argument("--workers", type=int, default=2, help="--all: processes (default 2)")
    p.add_argument("--prune", action="store_true", help="drop the cache entries of another recipe and exit")
    p.add_argument(
        "--recertify",
        action="store_true",
        help="--all: certify again from the smallest reserve every row that needed a larger one (after a tracker "
        "change)",
    )
    p.add_argument("--details", action="store_true", help="include the per-start solves in --json")
    p.add_argument(
        "--horizon-study",
        default=None,
        metavar="H1,H2,...",
        help="solve the row's full-limit NLP at these horizons (s) and compare (no cache)",
    )
    p.add_argument(
        "--starts",
        default=None,
        metavar="S1,S2",
        help=f"--horizon-study: the NLP's starts ({', '.join(STARTS)}; default the rows' {','.join(ROW_NLP.starts)})",
    )
    add_json_flag(p)
    p.set_defaults(run=run)


def _summary(b: dict, details: bool) -> dict:
    d = b.get("details", {})
    out = {k: b[k] for k in ("model", "foot", "kind", "site", "direction", "bound", "unit", "method", "limited_by")}
    if b["method"] == "exact":
        out.update(certified=None, reserve=None, replayed=None, start=None, horizon_s=None, solve_s=None)
    else:
        out.update({k: d.get(k) for k in ("certified", "reserve", "replayed", "start", "horizon_s", "solve_s",
                                          "bound_zero_lqr", "iterations", "certificate")})  # fmt: skip
    if details:
        out["details"] = d
    return out


def _text(o: dict) -> str:
    sign = "+" if o["direction"] > 0 else "-"
    text = (f"{o['model']} ({o['foot']}) {o['kind']} push at {o['site']} toward {sign}x: bound {o['bound']:.4g} "
            f"{o['unit']} [{o['method']}]")  # fmt: skip
    if o["method"] != "exact":
        text += (f", certified {o['certified']:.4g} with a {o['reserve']['torque_fraction']:.0%} torque / "
                 f"{o['reserve']['range_rad']:g} rad reserve, replayed {'yes' if o['replayed'] else 'NO'}; start "
                 f"{o['start']}, horizon {o['horizon_s']:g} s")  # fmt: skip
    return text


def _horizon_study(args: argparse.Namespace, bm) -> tuple[dict, str]:
    from mjbalance.analysis.bounds.horizon import horizon_study
    from mjbalance.cli.common import csv_list

    try:
        horizons = tuple(float(h) for h in csv_list(args.horizon_study))
    except ValueError:
        raise MjBalanceError(f"--horizon-study takes seconds separated by commas, got {args.horizon_study!r}") from None
    starts = ROW_NLP.starts if args.starts is None else tuple(csv_list(args.starts))
    config = replace(ROW_NLP, horizon_s=horizons[0], starts=starts)  # validates the starts
    out = horizon_study(bm, args.kind, args.site, args.direction, horizons, config)
    out["starts"] = list(starts)
    lines = [
        f"{out['model']} {out['foot']} {out['kind']} at {out['site']} toward {'+' if out['direction'] > 0 else '-'}x"
        f" (starts {', '.join(starts)})"
    ]
    lines += [
        f"  horizon {r['horizon_s']:g} s: {r['size']:.4g} {out['unit']} ({100 * r['relative']:+.2f} %), "
        f"{'converged' if r['success'] else 'NOT converged'}, {r['cpu_s']} CPU s"
        for r in out["runs"]
    ]
    lines.append(f"  within {100 * out['tolerance']:g} %: {'yes' if out['converged'] else 'no'}")
    return out, "\n".join(lines)


def run(args: argparse.Namespace) -> tuple[dict | list, str]:
    if args.method not in METHODS:
        raise MjBalanceError(f"unknown method {args.method!r}; valid: {', '.join(METHODS)}")
    nlp_config = replace(ROW_NLP, horizon_s=args.horizon)  # validates the horizon
    if args.prune:
        from mjbalance.analysis.bounds.cache import prune_stale

        dropped = prune_stale(nlp_config=nlp_config)
        return {"dropped": dropped}, f"dropped {len(dropped)} cache entries of another recipe"
    if args.all:
        if args.workers < 1:
            raise MjBalanceError(f"--workers must be >= 1, got {args.workers}")
        rows = shipped_rows()

        def progress(r: RowKey, entry: dict | None, err: str | None) -> None:
            what = f"bound {entry['bound']:.4g}" if entry else f"FAILED: {err}"
            print(f"limits: {r.name}: {what}", file=sys.stderr, flush=True)

        done = compute_rows(rows, workers=args.workers, refresh=args.refresh, nlp_config=nlp_config,
                            progress=progress, recertify_all=args.recertify)  # fmt: skip
        summaries = [_summary(e, args.details) for e in done.values()]
        missing = [r.name for r in rows if r not in done]
        text = "\n".join(_text(o) for o in summaries) + (f"\nmissing: {', '.join(missing)}" if missing else "")
        return summaries, text
    if args.recertify:
        raise MjBalanceError("--recertify goes with --all")
    if args.model is None or args.kind is None:
        raise MjBalanceError("limits needs --model and --kind (or --all)")
    if args.kind not in KINDS:
        raise MjBalanceError(f"unknown push kind {args.kind!r}; valid: {', '.join(KINDS)}")
    bm = model_from_args(args)
    if bm.foot_variant not in ("pinned", "contact"):
        raise MjBalanceError(f"bounds are for the pinned or contact foot, got {args.foot!r}")
    if args.horizon_study is not None:
        return _horizon_study(args, bm)
    if args.starts is not None:
        raise MjBalanceError("--starts goes with --horizon-study (the rows keep their own starts)")
    b = viability_bound(bm, args.kind, args.site, args.direction, method=args.method, nlp_config=nlp_config,
                        use_cache=not args.no_cache, allow_compute=True, refresh=args.refresh)  # fmt: skip
    out = _summary(b.to_json(), args.details)
    return out, _text(out)
