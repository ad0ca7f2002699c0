"""Take a screenshot of `tdem view` in headless Chromium (the README picture).

    python -m tdem.viewer.screenshot SCENE OUT.png [--broken-bonds 50] [--view-args ...]

Starts ``tdem view SCENE`` on a free port, opens it in headless Chromium with
software WebGL, lets the simulation run until the given number of bonds has
broken (or the run finishes, or ``--timeout`` passes), pauses it from the page,
hides the browser's "software rendering" notice and writes the PNG.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from tdem import io as tio
from tdem.viewer.browser import HeadlessBrowser

_HIDE_NOTICES = (
    "document.querySelectorAll('[class*=\"Notification\"]').forEach(e => e.style.display = 'none');"
    "true"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tdem.viewer.screenshot", description=__doc__.splitlines()[0])
    ap.add_argument("target", help="scene .toml or run folder")
    ap.add_argument("out", type=Path, help="PNG to write")
    ap.add_argument("--broken-bonds", type=int, default=0, help="wait until this many bonds broke")
    ap.add_argument("--displacement-mm", type=float, default=0.0, help="wait until this platen travel")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds to wait at most")
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=860)
    ap.add_argument("--view-args", nargs=argparse.REMAINDER, default=[],
                    help="further arguments for `tdem view` (last on the line)")
    args = ap.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="tdem-shot-"))
    status_file = tmp / "status.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tdem", "view", args.target, "--port", str(_free_port()),
         "--status-file", str(status_file), *args.view_args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    lines: list = []
    threading.Thread(target=lambda: [lines.append(l) for l in proc.stdout], daemon=True).start()

    def status() -> dict:
        try:
            return json.loads(status_file.read_text())
        except (OSError, json.JSONDecodeError):
            return {}

    try:
        deadline = time.monotonic() + args.timeout
        url = None
        while url is None:
            for line in list(lines):
                m = re.search(r"open (http://\S+)", line)
                if m:
                    url = m.group(1)
            if proc.poll() is not None or time.monotonic() > deadline:
                print("".join(lines), file=sys.stderr)
                return 1
            time.sleep(0.2)
        with HeadlessBrowser(width=args.width, height=args.height) as browser:
            browser.goto(url + "/")
            while time.monotonic() < deadline:
                st = status()
                if st.get("clients", 0) >= 1 and st.get("frames_drawn", 0) > 0:
                    done = (st.get("finished") or st.get("mode") == "replay"
                            or (st.get("broken_bonds", 0) >= args.broken_bonds
                                and st.get("displacement_mm", 0.0) >= args.displacement_mm))
                    if done:
                        break
                time.sleep(0.3)
            browser.click_button("Pause")
            time.sleep(3.0)
            browser.evaluate(_HIDE_NOTICES)
            time.sleep(1.0)
            tio._atomic_bytes(args.out, browser.screenshot_png())
            print(f"wrote {args.out}: {json.dumps(status())}")
        return 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


if __name__ == "__main__":
    sys.exit(main())
