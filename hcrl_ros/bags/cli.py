"""`hcrl bag info|repair`: a bag's episodes, steps, success and topics; a killed bag made complete again.
(The recorder's throughput is `hcrl bench recorder`: it needs ROS, this does not.)"""
from __future__ import annotations

import argparse
import json
import sys

from .report import bag_report, format_report, repair_bag


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`hcrl bag info|repair` (registered in hcrl_ros/cli.py)."""
    sub = parser.add_subparsers(dest="bag_command", required=True, metavar="SUBCOMMAND")
    info = sub.add_parser("info", help="episodes, steps, success rate, topics, counts, duration of a bag",
                          description="Summarise a bag directory or bare .mcap file (also a damaged one).")
    info.add_argument("bag", help="bag directory or .mcap file")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    rep = sub.add_parser("repair", help="rewrite a killed/truncated bag's readable messages as a complete bag",
                         description="Rewrite the readable messages of a killed or truncated bag as a complete "
                                     "bag, so that tools which need an indexed file (rosbags, ros2 bag) read it: "
                                     "in place, the damaged file kept beside as <file>.damaged, or into --output.")
    rep.add_argument("bag", help="bag directory or .mcap file")
    rep.add_argument("--output", "-o", default=None, help="write a new bag directory here instead of in place")


def main(args) -> int:
    if args.bag_command == "info":
        report = bag_report(args.bag)
        if args.json:
            print(json.dumps(report, indent=2))
        else:
            print(format_report(report))
        return 0
    if args.bag_command == "repair":
        result = repair_bag(args.bag, args.output)
        for p in result["problems"]:
            print(f"warning: {p}", file=sys.stderr)
        print(f"repaired: {result['messages']} messages -> {result['path']}")
        return 0
    raise SystemExit(f"unknown bag subcommand {args.bag_command}")
