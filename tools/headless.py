"""Headless Chromium, driven over the DevTools protocol on a pipe (no network, no extra package).

The viewer's tests, its screenshot and its frame-time measurement open the page in Debian's
`chromium` with WebGL2 through SwiftShader (software GL) and talk to it over
`--remote-debugging-pipe`: the browser reads NUL-terminated JSON commands on fd 3 and writes
replies and events on fd 4. That gives real input events (`Input.dispatchMouseEvent`), JavaScript
evaluation and screenshots with nothing but the standard library.
"""

from __future__ import annotations

import base64
import fcntl
import io as _io
import json
import os
import pathlib
import select
import shutil
import subprocess
import tempfile
import time

import imageio.v3
import numpy as np

from hafmat_jax.errors import InputError

#: Flags for WebGL2 through SwiftShader in a headless browser that reaches nothing outside.
CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--hide-scrollbars",
    "--disable-gpu-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--force-color-profile=srgb",
    "--mute-audio",
)

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    """The path of a Chromium executable on PATH (or $CHROMIUM), else None."""
    explicit = os.environ.get("CHROMIUM")
    if explicit:
        return shutil.which(explicit)
    for name in CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


def _above_stdio(fd: int) -> int:
    """A duplicate of `fd` numbered 10 or more (closing `fd`), clear of the protocol's 3 and 4."""
    high = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return high


class Chromium:
    """One headless Chromium with one page, sized `width` x `height` CSS pixels at scale 1.

    Use as a context manager; every call waits at most `timeout` seconds for its reply.
    """

    def __init__(self, width: int, height: int, *, executable: str | None = None, timeout=60.0):
        executable = executable or find_chromium()
        if executable is None:
            raise InputError("chromium not found: install Debian's 'chromium' package")
        self.width, self.height, self.timeout = int(width), int(height), float(timeout)
        self._profile = tempfile.mkdtemp(prefix="hafmat-chromium-")
        commands_read, self._commands = os.pipe()
        self._replies, replies_write = os.pipe()
        commands_read, replies_write = _above_stdio(commands_read), _above_stdio(replies_write)
        args = [
            executable,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={self._profile}",
            f"--window-size={self.width},{self.height}",
            "--remote-debugging-pipe",
            "about:blank",
        ]
        # The browser reads commands on fd 3 and writes replies on fd 4; bash puts the pipes there
        # (dash takes only one-digit fds), so no Python code runs between fork and exec (JAX's
        # threads make a Python-level preexec_fn unsafe).
        redirect = (
            f'exec "$@" 3<&{commands_read} 4>&{replies_write} {commands_read}<&- {replies_write}>&-'
        )
        self._process = subprocess.Popen(
            [shutil.which("bash") or "/bin/bash", "-c", redirect, "bash", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            pass_fds=(commands_read, replies_write),
        )
        os.close(commands_read)
        os.close(replies_write)
        self._buffer = b""
        self._next_id = 0
        self._session = None
        try:
            targets = self.call("Target.getTargets")["targetInfos"]
            page = next(t for t in targets if t["type"] == "page")
            attached = self.call("Target.attachToTarget", targetId=page["targetId"], flatten=True)
            self._session = attached["sessionId"]
            self.call("Page.enable")
            self.call("Runtime.enable")
            self.call(
                "Emulation.setDeviceMetricsOverride",
                width=self.width,
                height=self.height,
                deviceScaleFactor=1,
                mobile=False,
            )
        except BaseException:
            self.close()
            raise

    # -- protocol -------------------------------------------------------------------------------

    def _read_message(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("chromium did not answer in time")
            ready, _, _ = select.select([self._replies], [], [], left)
            if ready:
                chunk = os.read(self._replies, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed the DevTools pipe")
                self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def call(self, method: str, **params):
        """Send one DevTools command and return its result (events in between are dropped)."""
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params}
        if self._session is not None and not method.startswith("Target."):
            message["sessionId"] = self._session
        os.write(self._commands, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})

    # -- page -----------------------------------------------------------------------------------

    def evaluate(self, expression: str, *, await_promise: bool = False):
        """The JSON value of a JavaScript expression in the page."""
        result = self.call(
            "Runtime.evaluate",
            expression=expression,
            awaitPromise=await_promise,
            returnByValue=True,
        )
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text")
            raise RuntimeError(f"page error: {text}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float | None = None, poll: float = 0.02):
        """Poll until `expression` is truthy; returns its value."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise TimeoutError(f"page never made {expression!r} true")
            time.sleep(poll)

    def open(
        self,
        url: str,
        ready: str = "document.body && document.body.dataset.ready === '1'",
        error: str = "document.body && document.body.dataset.error",
    ):
        """Navigate to `url` and wait until `ready` holds (the viewer's first whole frame).

        Raises:
            RuntimeError: the page reported `error` (the viewer's one-line message) instead.
        """
        # The page being left must not answer for the next one while it is still there.
        self.evaluate(
            "document.body && (delete document.body.dataset.ready,"
            " delete document.body.dataset.error)"
        )
        self.call("Page.navigate", url=url)
        self.wait_for(f"({ready}) || ({error})")
        message = self.evaluate(error)
        if message:
            raise RuntimeError(f"{url}: {message}")

    def mouse(self, kind: str, x: float, y: float, *, pressed: bool = False):
        """One real mouse event: kind is "mousePressed", "mouseMoved" or "mouseReleased"."""
        params = {"type": kind, "x": x, "y": y, "button": "left" if pressed else "none"}
        if kind in ("mousePressed", "mouseReleased"):
            params.update(button="left", clickCount=1)
        params["buttons"] = 1 if pressed or kind == "mousePressed" else 0
        self.call("Input.dispatchMouseEvent", **params)

    def drag(self, start, end, steps: int = 8):
        """Press the left button at `start`, move in `steps` steps to `end`, release there."""
        (x0, y0), (x1, y1) = start, end
        self.mouse("mouseMoved", x0, y0)
        self.mouse("mousePressed", x0, y0)
        for k in range(1, steps + 1):
            t = k / steps
            self.mouse("mouseMoved", x0 + (x1 - x0) * t, y0 + (y1 - y0) * t, pressed=True)
        self.mouse("mouseReleased", x1, y1)

    def screenshot(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """The page's top-left `width` x `height` CSS pixels as a uint8 [H, W, 3] array."""
        clip = {
            "x": 0,
            "y": 0,
            "width": width or self.width,
            "height": height or self.height,
            "scale": 1,
        }
        data = self.call("Page.captureScreenshot", format="png", clip=clip)["data"]
        image = imageio.v3.imread(_io.BytesIO(base64.b64decode(data)), extension=".png")
        return np.asarray(image)[..., :3]

    def cpu_seconds(self) -> float:
        """CPU time (user + system) used so far by the browser and all its processes (Linux /proc).

        SwiftShader draws on the CPU, so the CPU time a frame costs says what it takes on an idle
        machine even when other jobs share the cores (wall time then grows, CPU time does not).
        """
        children: dict[int, list[int]] = {}
        times: dict[int, float] = {}
        ticks = os.sysconf("SC_CLK_TCK")
        for entry in pathlib.Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            pid = int(entry.name)
            children.setdefault(int(fields[1]), []).append(pid)  # field 4: the parent's pid
            times[pid] = (int(fields[11]) + int(fields[12])) / ticks  # fields 14, 15: utime, stime
        total, stack = 0.0, [self._process.pid]
        while stack:
            pid = stack.pop()
            total += times.get(pid, 0.0)
            stack.extend(children.get(pid, []))
        return total

    # -- lifetime -------------------------------------------------------------------------------

    def close(self):
        """End the browser (the process this object started) and remove its profile."""
        for fd in (getattr(self, "_commands", None), getattr(self, "_replies", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._commands = self._replies = None
        process = getattr(self, "_process", None)
        if process is not None and process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def file_url(path, query: str = "") -> str:
    """`file:///abs/path?query` for a local file."""
    url = pathlib.Path(path).resolve().as_uri()
    return f"{url}?{query}" if query else url
