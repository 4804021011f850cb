"""Re-record the runs in this folder after a deliberate change of the calibration or vision code
(as gpsd's ``regress-driver -b`` rebuilds its check files)::

    .venv/bin/python tests/data/runs/record.py

Starts ``wocfd serve --sim`` on ``scene.yaml``, runs a CAL (every step) and a VERIFY through the
command port and keeps each run's ``record.json`` and raw images as ``cal-full/`` and
``verify/``. Review the diff of the frames before committing.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))   # tests/ for daemonproc

from daemonproc import DaemonProcess  # noqa: E402


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="wocfd-record-") as tmp:
        state = Path(tmp) / "state"
        daemon = DaemonProcess(Path(tmp), "--sim", "--scene", str(HERE / "scene.yaml"),
                               "--state-dir", str(state), "--no-web").start()
        try:
            daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=60)
            replies = [daemon.ask("CALW,1,300"), daemon.ask("VERIFY,1,300")]
        finally:
            daemon.stop()
        print("\n".join(replies))
        if not (replies[0] == "OK,CALW,1" and replies[1].startswith("OK,VERIFY,1,")):
            return 1
        runs = sorted(p for p in (state / "audit").iterdir() if p.is_dir())
        for name, run in zip(("cal-full", "verify"), runs):
            target = HERE / name
            shutil.rmtree(target, ignore_errors=True)
            target.mkdir()
            for path in [run / "record.json", *sorted(run.glob("*.raw.png"))]:
                shutil.copy(path, target / path.name)
            print(f"{target}: {len(list(target.glob('*.raw.png')))} raw images")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
