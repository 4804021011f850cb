"""``wocfd cameras``: the V4L2 cameras this machine sees, with names, stable paths and modes."""

from __future__ import annotations

import argparse
import json
import sys

NONE_FOUND = ("No V4L2 cameras found (nothing in {sysfs} or {dev}/video*). Check the cable "
              "and `dmesg | tail` after plugging the camera in; network cameras are not "
              "listed here, use `wocfd snapshot --source URL`.")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "cameras", help="list V4L2 cameras with their names and supported modes",
        description="List the V4L2 (USB) cameras of this machine: device node, name, the "
                    "stable /dev/v4l/by-id path to put in the config, and every pixel format, "
                    "frame size and frame rate the driver offers. Exits 1 when there is none.")
    parser.add_argument("--json", action="store_true", help="print a JSON list instead")
    parser.add_argument("--sysfs-root", default="/sys/class/video4linux", help=argparse.SUPPRESS)
    parser.add_argument("--dev-root", default="/dev", help=argparse.SUPPRESS)
    parser.set_defaults(func=run)


def run(args) -> int:
    from ..drivers.v4l2_devices import describe_device, list_devices

    devices = list_devices(args.sysfs_root, args.dev_root)
    if args.json:
        json.dump([d.to_dict() for d in devices], sys.stdout, indent=2)
        sys.stdout.write("\n")
    elif not devices:
        print(NONE_FOUND.format(sysfs=args.sysfs_root, dev=args.dev_root))
    else:
        for dev in devices:
            print("\n".join(describe_device(dev)))
        print("\nPut the stable path in the config (camera: {driver: v4l2, device: PATH}); "
              "check the view with `wocfd snapshot --source PATH --out view.png`.")
    return 0 if devices else 1
