"""Headless Chromium driven over its DevTools protocol, for the report's browser test.

Why the DevTools protocol and not ``--screenshot`` + ``--enable-logging``: it reports console
errors, uncaught exceptions and every network request as structured events (no log scraping), it
can ask the page whether its images decoded, and it takes the screenshot after the plots have drawn
rather than after a guessed virtual-time budget. The network is disabled twice: a dead proxy and a
resolver that maps every host to nothing; any request that is not ``file:`` or ``data:`` is recorded.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader",  # software WebGL for the 3D plot
         "--proxy-server=127.0.0.1:9", "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
         "--hide-scrollbars"]
"""Loopback stays reachable (the viewer test's server on 127.0.0.1; the proxy bypasses loopback)."""


@dataclass
class PageResult:
    """What the browser saw while loading one page."""

    console_errors: list[str] = field(default_factory=list)
    """Console messages of level error, uncaught exceptions, failed loads."""
    requests: list[str] = field(default_factory=list)
    """URLs requested that are neither file: nor data: (must stay empty offline)."""
    evaluated: object = None
    """The value of the ``probe`` script run after the page settled."""
    screenshot: bytes = b""
    """PNG of the full page."""


class Chromium:
    """One headless browser with a fresh profile; ``load(url)`` returns a PageResult."""

    def __init__(self, width: int = 1300, height: int = 900) -> None:
        self.profile = Path(tempfile.mkdtemp(prefix="patchrecon-chromium-"))
        self.proc = subprocess.Popen(
            [CHROMIUM, *FLAGS, f"--user-data-dir={self.profile}", "--remote-debugging-port=0",
             f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.port = self._port()
        self.width, self.height, self._id = width, height, 0

    def _port(self, timeout: float = 60.0) -> int:
        marker = self.profile / "DevToolsActivePort"
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if marker.is_file() and marker.read_text().strip():
                return int(marker.read_text().split()[0])
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with code {self.proc.returncode}")
            time.sleep(0.1)
        raise TimeoutError("chromium did not open its DevTools port")

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _page_ws(self) -> str:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=10) as r:
            targets = json.loads(r.read())
        return next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")

    def load(self, url: str, ready: str, probe: str, timeout: float = 90.0) -> PageResult:
        """Open ``url``, wait until the JS expression ``ready`` is true, then evaluate ``probe``
        and take a full-page screenshot."""
        from websockets.sync.client import connect

        result = PageResult()
        with connect(self._page_ws(), max_size=None, open_timeout=20) as ws:
            session = _Session(ws, result)
            for domain in ("Runtime", "Log", "Network", "Page"):
                session.call(f"{domain}.enable")
            session.call("Page.navigate", url=url)
            session.wait_true(ready, timeout)
            result.evaluated = session.evaluate(probe)
            height = int(session.evaluate("document.documentElement.scrollHeight"))
            session.call("Emulation.setDeviceMetricsOverride", width=self.width, height=height,
                         deviceScaleFactor=1, mobile=False)
            time.sleep(1.0)  # let the plots redraw at the new viewport
            shot = session.call("Page.captureScreenshot", format="png", captureBeyondViewport=True)
            result.screenshot = base64.b64decode(shot["data"])
            session.drain(0.2)
        return result


class _Session:
    """Request / response over one DevTools websocket; events go into the PageResult."""

    def __init__(self, ws, result: PageResult) -> None:
        self.ws, self.result, self.next_id = ws, result, 0

    def call(self, method: str, timeout: float = 60.0, **params) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            msg = json.loads(self.ws.recv(timeout=timeout))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.event(msg)
        raise TimeoutError(method)

    def drain(self, seconds: float) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            try:
                self.event(json.loads(self.ws.recv(timeout=max(0.01, seconds - (time.monotonic() - t0)))))
            except TimeoutError:
                return

    def event(self, msg: dict) -> None:
        method, p = msg.get("method", ""), msg.get("params", {})
        if method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            self.result.console_errors.append(" ".join(str(a.get("value", a.get("description", "")))
                                                       for a in p.get("args", [])))
        elif method == "Runtime.exceptionThrown":
            self.result.console_errors.append(p["exceptionDetails"].get("exception", {}).get(
                "description", p["exceptionDetails"].get("text", "exception")))
        elif method == "Log.entryAdded" and p["entry"].get("level") == "error":
            self.result.console_errors.append(f"{p['entry'].get('source')}: {p['entry'].get('text')}")
        elif method == "Network.requestWillBeSent":
            url = p["request"]["url"]
            if not url.startswith(("file:", "data:", "blob:", "about:")):
                self.result.requests.append(url)

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression[:60]}: {r['exceptionDetails'].get('text')}")
        return r["result"].get("value")

    def wait_true(self, expression: str, timeout: float) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.evaluate(f"Boolean({expression})"):
                return
            self.drain(0.25)
        raise TimeoutError(f"page never satisfied: {expression}")
