"""``mjbalance models``: the four humanoids, their joints, limits, sites and masses."""

from __future__ import annotations

import argparse

from mjbalance import constants as C
from mjbalance.cli import add_json_flag
from mjbalance.core.models import load_model


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="list the models with their joints, limits, push sites and masses")
    p.add_argument("--foot", default="contact", help="contact, pinned or human")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[list[dict], str]:
    rows = [load_model(name, foot=args.foot).describe() for name in C.MODEL_NAMES]
    lines = []
    for r in rows:
        sites = ", ".join(f"{k} {v:.3f} m" for k, v in r["sites"].items())
        lines.append(
            f"{r['name']:<11} foot={r['foot']:<8} joints={','.join(r['joints'])}  mass {r['body_mass_kg']:.2f} kg "
            f"(+foot {r['total_mass_kg'] - r['body_mass_kg']:.2f})  CoM {r['com_height_m']:.3f} m above ankle\n"
            f"{'':<11} torque limits {r['torque_limit_nm']} N.m; sites (height above ankle): {sites}"
        )
    return rows, "\n".join(lines)
