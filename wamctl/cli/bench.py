"""``wamctl bench ...``: benchmarks that print one JSON object on stdout.

Each benchmark is a module in :mod:`wamctl.bench` exposing ``register(subparsers)``.
Human-readable progress and tables go to stderr so stdout stays valid JSON.
"""
from __future__ import annotations

import argparse

from . import _register_all

BENCHES = (
    "wamctl.bench.loop",
    "wamctl.bench.dmp",
    "wamctl.bench.learning",
    "wamctl.bench.ballcup",
    "wamctl.bench.can",
    "wamctl.bench.faults",
    "wamctl.bench.transfer",
)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench", help="benchmarks (print one JSON object)",
        description="Benchmarks. Each prints one JSON object on stdout; progress goes to stderr.")
    sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    sub.required = True
    _register_all(sub, BENCHES)
