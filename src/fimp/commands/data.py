"""``fimp data {sim,prepare,inspect}``."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="generate, prepare and inspect datasets")
    dsub = p.add_subparsers(dest="data_command", metavar="DATA_COMMAND")
    from fimp.commands import data_prepare, data_sim

    data_sim.register(dsub)
    data_prepare.register(dsub)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
