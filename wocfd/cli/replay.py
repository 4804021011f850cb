"""``wocfd replay RUN_DIR``: re-run the detections and the math of a recorded run and print the
frame and every difference from the record (:mod:`wocfd.replay`)."""

from __future__ import annotations

import json
import sys

from ..replay import replay_run


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "replay", help="re-run a recorded run's detections and math, print the differences",
        description="Re-run the detections and the calibration math of the run recorded in "
                    "RUN_DIR (an audit record: <state_dir>/audit/<run>) from its raw images and "
                    "robot poses. Nothing moves. Prints the frame and every difference from what "
                    "was recorded. Exits 0 when the replay matches the record exactly, 1 when it "
                    "differs, 2 when the record cannot be replayed.")
    parser.add_argument("run_dir", metavar="RUN_DIR", help="an audit record directory")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args) -> int:
    report = replay_run(args.run_dir)
    if args.json:
        json.dump(report.to_dict(), sys.stdout)
        sys.stdout.write("\n")
        return 0 if report.identical else 1
    doc = report.to_dict()
    print(f"run {report.run_id} ({report.verb}): recorded {report.recorded_outcome}, "
          f"replayed {report.replayed_outcome}" + (f" ({report.message})" if report.message
                                                    else ""))
    for label, key in (("recorded", "recorded"), ("replayed", "replayed")):
        frame = doc[key]
        if frame is not None:
            print(f"{label} frame: xyz " + " ".join(f"{v:.4f}" for v in frame["xyz_mm"]) +
                  " mm, rpy " + " ".join(f"{v:.5f}" for v in frame["rpy_deg"]) + " deg")
    if report.identical:
        print("identical: every detection, move and the frame match the record")
        return 0
    print(f"{len(report.differences)} difference{'s' if len(report.differences) != 1 else ''}:")
    for diff in report.differences:
        print(f"  {diff}")
    return 1
