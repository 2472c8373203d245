#!/usr/bin/env python3
"""The UI's Drive page in a real headless browser (Debian's `chromium`), against a real server.

Starts `unidwm serve` on free loopback ports and headless Chromium with its DevTools port,
opens `/ui` with a `unidwm sim` sequence and 4 frames of its truth, rolls out 4 frames and
checks that each is drawn with its truth under it, then follows the page's link to the Drive page, drives a short episode by filling the form
and pressing Drive, and checks what a person would see: one camera / bird's-eye frame per plan
(decoded, of the animation's size), the score table with every term in [0, 1], the ending in
the status line; then that a bad form value shows the server's message instead. Optionally
saves a screenshot of the page after a full 20 s episode:

    python3 tools/ui_drive_check.py --unidwm target/debug/unidwm [--screenshot docs/ui-drive.png]

Needs `websocket-client` (tools/requirements-ui.txt) for the DevTools protocol.
"""

import argparse
import base64
import functools
import http.server
import json
import os
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request

import websocket

from ui_screenshot import CorsHandler

SEED = 12000003
STEPS = 6
TERMS = 9


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(what, probe, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            value = probe()
            if value:
                return value
        except OSError:
            pass
        time.sleep(0.2)
    raise SystemExit(f"ui_drive_check: {what} did not happen within {timeout_s} s")


class Page:
    """One Chromium tab over the DevTools protocol."""

    def __init__(self, url):
        self.ws = websocket.create_connection(url, timeout=60, suppress_origin=True)
        self.next_id = 0

    def call(self, method, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv())
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise SystemExit(f"ui_drive_check: {method}: {reply['error']}")
                return reply["result"]

    def eval(self, expression):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True,
                           awaitPromise=True)
        if "exceptionDetails" in result:
            raise SystemExit(f"ui_drive_check: `{expression}` threw {result['exceptionDetails']}")
        return result["result"].get("value")

    def open(self, url):
        self.call("Page.navigate", url=url)
        wait_for(f"loading {url}", lambda: self.eval(
            f"location.href === {json.dumps(url)} && document.readyState === 'complete'"), 30)


def drive(page, seed, steps):
    """Fills the form, presses Drive and waits for the episode (or an error) to end."""
    page.eval(f"document.getElementById('seed').value = '{seed}';"
              f"document.getElementById('steps').value = '{steps}';"
              "document.getElementById('drive').click(); true")
    return wait_for("the episode's end", lambda: page.eval(
        "['ended', 'error'].includes(document.body.dataset.state) && document.body.dataset.state"),
        180)


def check_episode(page):
    shown = page.eval("""(() => {
        const img = document.getElementById('frame');
        const rows = [...document.querySelectorAll('#scores tr')];
        return {
          frames: Number(document.body.dataset.frames),
          end: document.body.dataset.end,
          src: img.src.slice(0, 22), width: img.naturalWidth, height: img.naturalHeight,
          terms: rows.map((r) => [r.dataset.term, Number(r.cells[1].textContent)]),
          status: document.getElementById('status').textContent,
          time: document.getElementById('t').textContent,
        };
    })()""")
    print(f"ui_drive_check: the page shows {json.dumps(shown)}")
    problems = []
    end = shown["end"]
    if end not in ("completed", "at_fault_collision", "off_road"):
        problems.append(f"no known ending: {end!r}")
    if not (1 <= shown["frames"] <= STEPS) or (end == "completed" and shown["frames"] != STEPS):
        problems.append(f"{shown['frames']} frames for {STEPS} plans ending {end}")
    if shown["src"] != "data:image/png;base64," or (shown["width"], shown["height"]) != (708, 256):
        problems.append(f"the frame is not the 708 x 256 animation frame: {shown}")
    if len(shown["terms"]) != TERMS or not all(0.0 <= v <= 1.0 for _, v in shown["terms"]):
        problems.append(f"the score table is not {TERMS} terms in [0, 1]: {shown['terms']}")
    if shown["terms"] and shown["terms"][0][0] != "composite":
        problems.append("the composite is not the table's first row")
    if end.replace("_", " ") not in shown["status"]:
        problems.append(f"the status line does not say how it ended: {shown['status']!r}")
    return problems


def check_rollout(page, base, unidwm, tmp):
    """/ui with a sim sequence's 4 frames and 4 of its truth: predict rolls out 4 frames, drawn
    in a row at the frames' size with the truth under them."""
    seq = pathlib.Path(tmp) / "seq"
    subprocess.run([unidwm, "sim", "--seed", "1000001", "--command", "left",
                    "--future-frames", "4", "--out", str(seq)], check=True, capture_output=True)
    meta = json.loads((seq / "sequence.json").read_text())
    files = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(CorsHandler, directory=str(seq)))
    threading.Thread(target=files.serve_forever, daemon=True).start()
    try:
        root = f"http://127.0.0.1:{files.server_address[1]}"
        frames = ",".join(f"{root}/{name}" for name in meta["frames"] + meta["future"])
        page.open(f"{base}/ui?frames={frames}&horizon=4&run=predict")
        wait_for("the rollout", lambda: page.eval(
            "document.body.dataset.done === 'predict' || "
            "document.getElementById('status').className === 'error'"), 180)
        shown = page.eval("""(() => {
            const c = document.getElementById('rollout'), g = c.getContext('2d');
            const lit = (x, y) => Array.from(g.getImageData(x, y, 1, 1).data.slice(0, 3))
              .some((v) => v > 40);
            const [w, h] = [224, 128], scale = Math.min(c.width / (4 * w + 18), 1.5);
            const cells = [0, 1, 2, 3].map((i) => [i * (w + 6) * scale + w * scale / 2]);
            return {
              caption: document.getElementById('rollout-caption').textContent,
              status: document.getElementById('status').textContent,
              height: c.height,
              predicted: cells.map(([x]) => lit(x, h * scale / 4)),
              truth: cells.map(([x]) => lit(x, (h + 6) * scale + h * scale / 4)),
            };
        })()""")
    finally:
        files.shutdown()
    print(f"ui_drive_check: the rollout shows {json.dumps(shown)}")
    problems = []
    if "4 predicted frame(s) of 224x128" not in shown["caption"]:
        problems.append(f"the rollout is not 4 frames at the frames' 224 x 128: {shown}")
    if "the truth below" not in shown["caption"] or not all(shown["truth"]):
        problems.append(f"the truth is not drawn under the rollout: {shown}")
    if not all(shown["predicted"]):
        problems.append(f"a predicted frame is not drawn: {shown}")
    return problems


def run(args, tmp):
    http_port, grpc_port, devtools_port = free_port(), free_port(), free_port()
    base = f"http://127.0.0.1:{http_port}"
    server = subprocess.Popen(
        [args.unidwm, "serve", "--addr", f"127.0.0.1:{http_port}",
         "--grpc-addr", f"127.0.0.1:{grpc_port}"],
        env={**os.environ, "RUST_LOG": "warn"}, stdout=subprocess.DEVNULL)
    browser = subprocess.Popen(
        [args.chromium, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
         f"--remote-debugging-port={devtools_port}", f"--user-data-dir={tmp}/profile",
         "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for("the server's readiness", lambda: urllib.request.urlopen(
            f"{base}/health/ready", timeout=2).status == 200, 120)
        tabs = wait_for("Chromium's DevTools", lambda: json.loads(urllib.request.urlopen(
            f"http://127.0.0.1:{devtools_port}/json/list", timeout=2).read()), 60)
        page = Page(next(t for t in tabs if t["type"] == "page")["webSocketDebuggerUrl"])
        page.call("Page.enable")
        page.call("Runtime.enable")
        page.call("Emulation.setDeviceMetricsOverride", width=1440, height=760,
                  deviceScaleFactor=1, mobile=False)
        problems = check_rollout(page, base, args.unidwm, tmp)
        page.open(f"{base}/ui")
        link = page.eval("(document.querySelector('a[href=\"/ui/drive\"]') || {}).href")
        if link != f"{base}/ui/drive":
            return [f"/ui has no link to the Drive page (found {link!r})"]
        page.open(link)
        state = drive(page, SEED, STEPS)
        if state != "ended":
            return [f"the drive ended in {state}: " + page.eval(
                "document.getElementById('status').textContent")]
        problems += check_episode(page)
        state = drive(page, SEED, 99)
        message = page.eval("document.getElementById('status').textContent")
        if state != "error" or "400 steps" not in message or "1 to 40" not in message:
            problems.append(f"steps=99 shows {state}: {message!r}")
        if args.screenshot:
            drive(page, SEED, 40)
            shot = page.call("Page.captureScreenshot", format="png")
            pathlib.Path(args.screenshot).write_bytes(base64.b64decode(shot["data"]))
            print(f"ui_drive_check: wrote {args.screenshot} (a full 20 s episode)")
        return problems
    finally:
        server.terminate()
        stop_process_group(browser)
        server.wait(timeout=30)


def stop_process_group(process, timeout=30):
    """Ends `process` and every process of its group (its own session): Chromium's renderer
    and utility processes outlive the browser process for a moment and went on writing to the
    profile while its directory was being removed (a CI run failed on "Directory not empty")."""
    group = process.pid  # a session leader: its group's id is its pid
    try:
        os.killpg(group, signal.SIGTERM)
    except ProcessLookupError:
        return
    process.wait(timeout=timeout)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.killpg(group, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.killpg(group, signal.SIGKILL)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--unidwm", default="target/debug/unidwm")
    p.add_argument("--chromium", default=shutil.which("chromium") or "chromium")
    p.add_argument("--screenshot", help="save a screenshot of the finished episode here")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        problems = run(args, tmp)
    for problem in problems:
        print(f"ui_drive_check: FAIL: {problem}")
    if problems:
        sys.exit(1)
    print("ui_drive_check: /ui rolled out 4 frames over their truth; the Drive page drove an "
          "episode and showed its frames and scores")


if __name__ == "__main__":
    main()
