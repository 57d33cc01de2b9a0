"""Headless Chromium for the tests: install it (Debian package) if missing, load a page,
read back what a user would see, through the DevTools protocol (``websockets``).

:func:`chromium` returns the browser's path or the reason it cannot be had (the test then
skips with that reason); :func:`inspect_page` loads a file and returns its images'
natural sizes and every console error, uncaught exception and failed load.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["chromium", "inspect_page"]

_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def _find() -> str | None:
    return next((p for p in map(shutil.which, _NAMES) if p), None)


def _apt(*args: str, attempts: int = 20) -> subprocess.CompletedProcess[str]:
    """``apt-get args``, retried while another apt holds the dpkg lock."""
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    for _ in range(attempts):
        res = subprocess.run(["apt-get", *args], capture_output=True, text=True, env=env,
                             timeout=900)
        if res.returncode == 0 or "lock" not in (res.stderr + res.stdout).lower():
            return res
        time.sleep(15)
    return res


def chromium() -> tuple[str | None, str]:
    """The path of a Chromium, installing Debian's ``chromium`` if needed; or the reason not.

    Returns
    -------
    (path or None, reason)
    """
    found = _find()
    if found:
        return found, ""
    if shutil.which("apt-get") is None:
        return None, "no chromium and no apt-get to install it"
    if os.geteuid() != 0:
        return None, "no chromium, and installing it with apt-get needs root"
    upd = _apt("update")
    if upd.returncode != 0:
        return None, f"apt-get update failed: {upd.stderr.strip()[-300:]}"
    res = _apt("install", "-y", "--no-install-recommends", "chromium")
    if res.returncode != 0:
        return None, f"apt-get install chromium failed: {res.stderr.strip()[-300:]}"
    found = _find()
    return (found, "") if found else (None, "chromium installed but not on PATH")


class _Cdp:
    """One DevTools websocket: commands with ids, events collected as they come."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.next_id = 0
        self.events: list[dict[str, Any]] = []

    def call(self, method: str, timeout: float = 30.0, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        my = self.next_id
        self.ws.send(json.dumps({"id": my, "method": method, "params": params}))
        deadline = time.time() + timeout
        while time.time() < deadline:
            msg = json.loads(self.ws.recv(timeout=max(deadline - time.time(), 0.01)))
            if msg.get("id") == my:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return dict(msg.get("result", {}))
            self.events.append(msg)
        raise TimeoutError(method)

    def wait_event(self, method: str, timeout: float = 30.0) -> dict[str, Any]:
        for ev in self.events:
            if ev.get("method") == method:
                return ev
        deadline = time.time() + timeout
        while time.time() < deadline:
            msg = json.loads(self.ws.recv(timeout=max(deadline - time.time(), 0.01)))
            self.events.append(msg)
            if msg.get("method") == method:
                return msg
        raise TimeoutError(method)

    def drain(self, seconds: float) -> None:
        deadline = time.time() + seconds
        while time.time() < deadline:
            try:
                self.events.append(json.loads(self.ws.recv(timeout=max(
                    deadline - time.time(), 0.01))))
            except TimeoutError:
                return


_IMAGES_JS = """JSON.stringify(Array.from(document.images).map(i => ({
  alt: i.alt, id: i.id, complete: i.complete, naturalWidth: i.naturalWidth,
  naturalHeight: i.naturalHeight, src: i.src.slice(0, 40)})))"""


def inspect_page(browser: str, page: Path, timeout: float = 60.0) -> dict[str, Any]:
    """Load ``page`` in headless ``browser``; what it shows and what went wrong.

    Returns
    -------
    dict
        ``images`` (alt, id, complete, naturalWidth, naturalHeight per ``<img>``),
        ``errors`` (console errors, uncaught exceptions, failed loads, as text),
        ``title``, ``text`` (the body's inner text), ``tables`` (count).
    """
    profile = Path(tempfile.mkdtemp(prefix="nhfleet-chromium-"))
    proc = subprocess.Popen(
        [browser, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
         "--disable-dev-shm-usage", "--remote-debugging-port=0",
         f"--user-data-dir={profile}", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.time() + timeout
        while not (port_file.is_file() and port_file.read_text().count("\n") >= 1):
            if proc.poll() is not None:
                raise RuntimeError(f"{browser} exited with code {proc.returncode}")
            if time.time() > deadline:
                raise TimeoutError("chromium did not open its DevTools port")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        from urllib.request import urlopen

        with urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            targets = json.loads(r.read())
        target = next(t for t in targets if t.get("type") == "page")
        from websockets.sync.client import connect

        with connect(target["webSocketDebuggerUrl"], max_size=None, open_timeout=20) as ws:
            cdp = _Cdp(ws)
            for domain in ("Page", "Runtime", "Log", "Network"):
                cdp.call(f"{domain}.enable")
            cdp.call("Page.navigate", url=page.resolve().as_uri())
            cdp.wait_event("Page.loadEventFired", timeout=timeout)
            cdp.drain(0.5)  # late console messages
            images = json.loads(cdp.call("Runtime.evaluate", expression=_IMAGES_JS,
                                         returnByValue=True)["result"]["value"])
            info = cdp.call("Runtime.evaluate", returnByValue=True, expression=(
                "JSON.stringify({title: document.title, text: document.body.innerText, "
                "tables: document.querySelectorAll('table').length})"))
            shown = json.loads(info["result"]["value"])
        errors = []
        for ev in cdp.events:
            m, p = ev.get("method"), ev.get("params", {})
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                errors.append("console: " + " ".join(str(a.get("value", a.get(
                    "description", ""))) for a in p.get("args", [])))
            elif m == "Runtime.exceptionThrown":
                errors.append("exception: " + json.dumps(p.get("exceptionDetails", {}))[:300])
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                errors.append("log: " + p["entry"].get("text", ""))
            elif m == "Network.loadingFailed":
                errors.append("load failed: " + str(p.get("errorText")))
        return {"images": images, "errors": errors, **shown}
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        shutil.rmtree(profile, ignore_errors=True)
