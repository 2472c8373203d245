#!/usr/bin/env python3
"""Screenshot of the server's page (`GET /ui`) after a plan and a prediction on a sim sequence.

Renders a `unidwm sim` sequence, serves its frames on a loopback port, opens
`/ui?frames=...&run=plan,predict` of a running server in headless Chromium (Debian's `chromium`
package) and saves the screenshot:

    target/release/unidwm serve &
    python3 tools/ui_screenshot.py --server http://127.0.0.1:8080 --out docs/ui.png

Standard library only.
"""

import argparse
import functools
import http.server
import json
import pathlib
import shutil
import subprocess
import tempfile
import threading


class CorsHandler(http.server.SimpleHTTPRequestHandler):
    """Static files that the page (another origin) may fetch."""

    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args):
        pass


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--server", default="http://127.0.0.1:8080")
    p.add_argument("--unidwm", default="target/release/unidwm")
    p.add_argument("--seed", type=int, default=1000001)
    p.add_argument("--command", default="left")
    p.add_argument("--out", default="docs/ui.png")
    p.add_argument("--chromium", default=shutil.which("chromium") or "chromium")
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        seq = pathlib.Path(tmp) / "seq"
        subprocess.run(
            [args.unidwm, "sim", "--seed", str(args.seed), "--command", args.command,
             "--out", str(seq)],
            check=True,
            capture_output=True,
        )
        speed = json.loads((seq / "sequence.json").read_text())["ego"][-1]["velocity"][0]
        handler = functools.partial(CorsHandler, directory=str(seq))
        files = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=files.serve_forever, daemon=True).start()
        base = f"http://127.0.0.1:{files.server_address[1]}"
        frames = ",".join(f"{base}/frame{i}.png" for i in range(4))
        url = (f"{args.server}/ui?frames={frames}&command={args.command}"
               f"&speed={speed:.2f}&run=plan,predict")
        profile = pathlib.Path(tmp) / "profile"
        out = pathlib.Path(args.out).resolve()
        subprocess.run(
            [args.chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
             "--no-first-run", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", f"--user-data-dir={profile}", "--hide-scrollbars",
             "--window-size=1400,1040", "--virtual-time-budget=60000", f"--screenshot={out}",
             url],
            check=True,
            capture_output=True,
            timeout=300,
        )
        files.shutdown()
    print(f"wrote {out} ({url})")


if __name__ == "__main__":
    main()
