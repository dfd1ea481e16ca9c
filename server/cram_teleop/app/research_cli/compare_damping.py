"""`cram-teleop compare-damping [--out DIR]`: the same trajectories for each damping choice
(and each self-motion choice), in a markdown table and JSON."""

from __future__ import annotations

import argparse
from pathlib import Path

from cram_teleop.app.research_cli import parse_weight, progress_bars

QUICK_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, default=Path("data/compare"), help="output folder (md, json, png)"
    )
    parser.add_argument(
        "--doc",
        type=Path,
        default=None,
        help="also write the markdown here (e.g. docs/damping-comparison.md)",
    )
    parser.add_argument(
        "--quick", action="store_true", help=f"cut every scenario to {QUICK_S:g} s (a smoke test)"
    )
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="cut every scenario to S s"
    )
    parser.add_argument(
        "--scenarios", default=None, help="comma-separated subset: mid,straighten,fold,boundary"
    )
    parser.add_argument(
        "--methods",
        default=None,
        help="comma-separated subset of the damping keys: none,constant_0.005,constant_0.02,"
        "lci,isotropy,harmonic_isotropy,whim",
    )
    parser.add_argument(
        "--no-null-space", action="store_true", help="skip the null-space comparison"
    )
    parser.add_argument(
        "--W",
        default=None,
        help="task ellipsoid of Δ_W: 3 diagonal or 9 numbers (default: the peg-in-hole W)",
    )
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument(
        "--from-json",
        type=Path,
        default=None,
        metavar="FILE",
        help="do not run: render the report of a previous comparison.json again",
    )


def command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this run (written into the report)."""
    parts = ["cram-teleop", "compare-damping", "--out", str(args.out)]
    if args.doc is not None:
        parts += ["--doc", str(args.doc)]
    if args.quick:
        parts.append("--quick")
    if args.duration is not None:
        parts += ["--duration", f"{args.duration:g}"]
    for flag, value in (("--scenarios", args.scenarios), ("--methods", args.methods)):
        if value:
            parts += [flag, value]
    if args.no_null_space:
        parts.append("--no-null-space")
    if args.W is not None:
        parts += ["--W", args.W]
    if args.workers != 2:
        parts += ["--workers", str(args.workers)]
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    import json

    from cram_teleop.research import compare

    if args.from_json is not None:
        result, command = compare.result_from_json(json.loads(args.from_json.read_text()))
        for p in compare.write_report(result, args.out, command, args.doc):
            print(p)
        return 0

    W = parse_weight(args.W)
    methods = compare.damping_methods(W)
    if args.methods:
        keep = args.methods.split(",")
        unknown = set(keep) - {m.key for m in methods}
        if unknown:
            print(f"cram-teleop compare-damping: unknown method(s) {sorted(unknown)}")
            return 2
        methods = [m for m in methods if m.key in keep]
    ns = [] if args.no_null_space else compare.null_space_methods(W)
    duration = QUICK_S if args.quick else args.duration
    names = args.scenarios.split(",") if args.scenarios else None
    with progress_bars() as bar:
        advance = None

        def progress(done: int, total: int) -> None:
            nonlocal advance
            if advance is None:
                advance = bar("damping comparison (runs)", total)
            advance(1)

        try:
            result = compare.run_comparison(
                scenario_names=names,
                methods=methods,
                ns_methods=ns,
                duration_s=duration,
                workers=args.workers,
                progress=progress,
                W=W,
            )
        except ValueError as exc:
            print(f"cram-teleop compare-damping: {exc}")
            return 2
    paths = compare.write_report(result, args.out, command_line(args), args.doc)
    for p in paths:
        print(p)
    for c in result.claims:
        verdict = {True: "holds", False: "does not hold", None: "not decided"}[c["holds"]]
        print(f"- {c['claim']}: {verdict}")
    return 0
