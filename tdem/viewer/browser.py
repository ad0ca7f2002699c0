"""Drive a headless Chromium through the DevTools protocol (tests, README screenshots).

The browser is the real binary (not a wrapper script) started in its own
process group with software WebGL (SwiftShader), so it needs no GPU or display
and :meth:`HeadlessBrowser.close` can stop it and every helper process it
spawned. The protocol client is the ``websockets`` package viser already
depends on; nothing else is needed.
"""
from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Optional

# Real binaries first: /usr/bin/chromium is a shell script on Debian, and a
# script in between would make the browser's own process hard to stop.
_CANDIDATES = (
    "/usr/lib/chromium/chromium-headless-shell",
    "/usr/lib/chromium-headless-shell/chromium-headless-shell",
    "/usr/lib/chromium/chromium",
    "/usr/lib/chromium-browser/chromium-browser",
)


def find_chromium() -> Optional[str]:
    """Path of a Chromium binary, or None (install one with .ci/install-browser.sh)."""
    env = os.environ.get("TDEM_CHROMIUM")
    if env:
        return env if os.access(env, os.X_OK) else None
    for path in _CANDIDATES:
        if os.path.isfile(path) and os.access(path, os.X_OK):
            return path
    for name in ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class HeadlessBrowser:
    """One headless Chromium page; use as a context manager so it is always stopped."""

    def __init__(self, binary: Optional[str] = None, width: int = 1400, height: int = 900,
                 start_timeout_s: float = 60.0):
        self.binary = binary or find_chromium()
        if not self.binary:
            raise RuntimeError("no Chromium found; run .ci/install-browser.sh")
        self.width, self.height = width, height
        self.user_data_dir = tempfile.mkdtemp(prefix="tdem-chromium-")
        self._log = open(Path(self.user_data_dir).parent / f"{Path(self.user_data_dir).name}.log", "wb")
        args = [
            self.binary,
            "--headless",
            "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
            "--no-sandbox", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-first-run", "--disable-extensions",
            "--disable-dev-shm-usage", "--hide-scrollbars", "--mute-audio",
            f"--user-data-dir={self.user_data_dir}",
            "--remote-debugging-port=0",
            f"--window-size={width},{height}",
            "about:blank",
        ]
        # Own session = own process group: close() kills the renderer and GPU helpers too.
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=self._log,
                                     start_new_session=True)
        self._ws = None
        self._id = 0
        try:
            self._connect(start_timeout_s)
        except BaseException:
            self.close()
            raise

    def _connect(self, timeout_s: float) -> None:
        from websockets.sync.client import connect

        port_file = Path(self.user_data_dir) / "DevToolsActivePort"
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"Chromium exited with status {self.proc.returncode}")
            if port_file.exists():
                text = port_file.read_text().split()
                if text:
                    port = int(text[0])
                    break
            if time.monotonic() > deadline:
                raise RuntimeError("Chromium did not open its DevTools port in time")
            time.sleep(0.1)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=10) as resp:
            targets = json.load(resp)
        page = next(t for t in targets if t.get("type") == "page")
        self._ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout_s)
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=self.width, height=self.height,
                  deviceScaleFactor=1, mobile=False)

    def call(self, method: str, timeout_s: float = 60.0, **params) -> dict:
        self._id += 1
        my_id = self._id
        self._ws.send(json.dumps({"id": my_id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"DevTools call {method} got no answer in {timeout_s} s")
            msg = json.loads(self._ws.recv(timeout=remaining))
            if msg.get("id") == my_id:
                if "error" in msg:
                    raise RuntimeError(f"DevTools {method}: {msg['error']}")
                return msg.get("result", {})

    def goto(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"page script failed: {r['exceptionDetails'].get('text')}")
        return r.get("result", {}).get("value")

    def click_button(self, label: str) -> bool:
        """Click the first <button> whose visible text is ``label``; False if none."""
        js = (
            "(() => { const b = [...document.querySelectorAll('button')]"
            f".find(e => e.innerText.trim() === {json.dumps(label)});"
            " if (!b) return false; b.click(); return true; })()"
        )
        return bool(self.evaluate(js))

    def screenshot_png(self) -> bytes:
        r = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=False)
        return base64.b64decode(r["data"])

    def close(self) -> None:
        try:
            if self._ws is not None:
                self._ws.close()
        except Exception:
            pass
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout=5)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        self._log.close()
        shutil.rmtree(self.user_data_dir, ignore_errors=True)
        try:
            os.unlink(self._log.name)
        except OSError:
            pass

    def __enter__(self) -> "HeadlessBrowser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
