"""Screenshot of the Rerun web viewer playing a recording, in headless Chromium.

    python docs/replay/screenshot.py FILE.rrd OUT.png [WAIT_S]

Serves FILE.rrd over HTTP (port 8000), starts Rerun's own web viewer (`rerun --web-viewer`,
port 9090, WebGL), opens it on the file in headless Chromium (WebGL on the CPU through
SwiftShader) and, WAIT_S seconds later, saves a screenshot through the DevTools protocol. The
viewer plays the recording from the start, slowly on a software renderer (on this project's
loaded 2-core machine 10 simulated seconds in 300 s), so WAIT_S picks the moment shown. Needs
`chromium` (Debian: apt-get install chromium), the viz extra and `websockets`.
"""

import asyncio
import base64
import functools
import http.server
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

import websockets

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--enable-unsafe-swiftshader",  # WebGL on the CPU
    "--window-size=1600,900", "--remote-debugging-port=9222",
]  # fmt: skip


class _CorsHandler(http.server.SimpleHTTPRequestHandler):
    """Static files that the viewer (another port: another origin) may fetch."""

    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args):
        pass


async def _capture(ws_url: str) -> bytes:
    async with websockets.connect(ws_url, max_size=2**27) as ws:
        await ws.send(json.dumps({"id": 1, "method": "Page.captureScreenshot"}))
        while True:
            message = json.loads(await ws.recv())
            if message.get("id") == 1:
                return base64.b64decode(message["result"]["data"])


def _devtools_page() -> dict:
    for _ in range(60):
        try:
            pages = json.load(urllib.request.urlopen("http://127.0.0.1:9222/json"))
            return next(p for p in pages if p["type"] == "page")
        except (OSError, StopIteration):
            time.sleep(1)
    raise RuntimeError("Chromium's DevTools endpoint did not come up")


def main(rrd: str, out: str, wait_s: float = 60.0) -> None:
    rrd = Path(rrd).resolve()
    handler = functools.partial(_CorsHandler, directory=str(rrd.parent))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 8000), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    viewer = subprocess.Popen(
        ["rerun", "--web-viewer", "--web-viewer-port", "9090", "--port", "9876",
         "--renderer", "webgl"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,  # `rerun` is a launcher: its viewer is a child process
    )  # fmt: skip
    time.sleep(5)
    file_url = urllib.parse.quote(f"http://127.0.0.1:8000/{rrd.name}", safe="")
    page_url = f"http://127.0.0.1:9090/?url={file_url}&renderer=webgl"
    browser = subprocess.Popen(
        ["chromium", *CHROMIUM_FLAGS, f"--user-data-dir={tempfile.mkdtemp()}", page_url],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        page = _devtools_page()
        time.sleep(wait_s)
        Path(out).write_bytes(asyncio.run(_capture(page["webSocketDebuggerUrl"])))
    finally:
        browser.terminate()
        os.killpg(viewer.pid, signal.SIGTERM)
        browser.wait(timeout=30)
        viewer.wait(timeout=30)
        server.shutdown()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], *(float(a) for a in sys.argv[3:4]))
