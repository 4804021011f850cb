"""Calibrate a work object through wocfd's OPC UA face and print the frame (docs/opcua.md).

    wocfd serve --sim --opcua-port 4840 &
    python examples/opcua_calibrate.py opc.tcp://127.0.0.1:4840/wocfd/ --user sim --password sim

Calls VisionSystem/VisionStateMachine/AutomaticModeStateMachine/StartCalibration, watches the
automatic mode's CurrentState (SingleExecution while it runs) through a subscription, and reads
ResultManagement/Results/WorkObject<n> when the run has ended. Exit status 0 when the frame was
stored, 1 when the run failed or was refused.
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from asyncua import Client, ua

NAMESPACE = "urn:wocfd:opcua:machinevision"


class StateChanges:
    def __init__(self):
        self.changed = asyncio.Event()

    def datachange_notification(self, node, value, data):
        print(f"  state: {value.Text}")
        self.changed.set()


async def calibrate(url: str, user: str, password: str, wobj: int, full: bool,
                    timeout_s: float) -> int:
    client = Client(url, timeout=10)
    client.set_user(user)
    client.set_password(password)
    async with client:
        idx = await client.get_namespace_index(NAMESPACE)

        async def node(*path):
            return await client.nodes.objects.get_child([f"{idx}:{p}" for p in path])

        auto = await node("VisionSystem", "VisionStateMachine", "AutomaticModeStateMachine")
        status = await node("VisionSystem", "Status", "State")
        changes = StateChanges()
        subscription = await client.create_subscription(100, changes)
        await subscription.subscribe_data_change(await auto.get_child(f"{idx}:CurrentState"))
        try:
            job = await auto.call_method(f"{idx}:StartCalibration",
                                         ua.Variant(wobj, ua.VariantType.UInt16), full)
        except ua.UaStatusCodeError as err:
            last = await (await node("VisionSystem", "Status", "LastError")).read_value()
            print(f"refused: {err} ({last})", file=sys.stderr)
            return 1
        print(f"calibrating work object {wobj}: job {job}")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while await status.read_value() == "BUSY":
            if loop.time() > deadline:
                await auto.call_method(f"{idx}:Abort")
                print(f"no result within {timeout_s:g} s: aborted", file=sys.stderr)
                return 1
            changes.changed.clear()
            try:
                await asyncio.wait_for(changes.changed.wait(), 1.0)
            except asyncio.TimeoutError:
                pass
        state = await status.read_value()
        if state != "DONE":
            code = await (await node("VisionSystem", "Status", "ErrorCode")).read_value()
            print(f"calibration ended {state}, code {code}", file=sys.stderr)
            return 1
        result = ("VisionSystem", "ResultManagement", "Results", f"WorkObject{wobj}")
        values = {}
        for name in ("X", "Y", "Z", "Roll", "Pitch", "Yaw", "Uncertainty", "Residual",
                     "ResultId", "CreationTime"):
            values[name] = await (await node(*result, name)).read_value()
        print("frame base_T_wobj: x {X:.3f} y {Y:.3f} z {Z:.3f} mm, roll {Roll:.4f} pitch "
              "{Pitch:.4f} yaw {Yaw:.4f} deg".format(**values))
        print("uncertainty {Uncertainty:.3f} mm (95 %), residual {Residual:.3f} mm, "
              "stored {CreationTime:%Y-%m-%d %H:%M:%S} UTC by run {ResultId}".format(**values))
        await subscription.delete()
        return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("url", help="the endpoint, e.g. opc.tcp://127.0.0.1:4840/wocfd/")
    parser.add_argument("--user", required=True)
    parser.add_argument("--password", required=True)
    parser.add_argument("--wobj", type=int, default=1, help="work object id (default 1)")
    parser.add_argument("--full", action="store_true", help="redo the camera steps")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds (default 600)")
    args = parser.parse_args()
    return asyncio.run(calibrate(args.url, args.user, args.password, args.wobj, args.full,
                                 args.timeout))


if __name__ == "__main__":
    raise SystemExit(main())
