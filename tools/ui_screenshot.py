#!/usr/bin/env python3
"""Screenshot of the server's page (`GET /ui`) after a plan and a prediction on a sim sequence.

Renders a `unidwm sim` sequence with 4 frames of truth after its history, serves them on a
loopback port, opens `/ui?frames=...&horizon=4&run=plan,predict` of a running server in headless
Chromium (Debian's `chromium` package), so that the page shows the 4-frame rollout over the
truth, and saves the screenshot:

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
             "--future-frames", "4", "--out", str(seq)],
            check=True,
            capture_output=True,
        )
        sequence = json.loads((seq / "sequence.json").read_text())
        speed = sequence["ego"][-1]["velocity"][0]
        handler = functools.partial(CorsHandler, directory=str(seq))
        files = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=files.serve_forever, daemon=True).start()
        base = f"http://127.0.0.1:{files.server_address[1]}"
        frames = ",".join(f"{base}/{name}" for name in sequence["frames"] + sequence["future"])
        url = (f"{args.server}/ui?frames={frames}&command={args.command}"
               f"&speed={speed:.2f}&horizon=4&run=plan,predict")
        profile = pathlib.Path(tmp) / "profile"
        out = pathlib.Path(args.out).resolve()
        subprocess.run(
            [args.chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
             "--no-first-run", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", f"--user-data-dir={profile}", "--hide-scrollbars",
             "--window-size=1400,1320", "--virtual-time-budget=60000", f"--screenshot={out}",
             url],
            check=True,
            capture_output=True,
            timeout=300,
        )
        files.shutdown()
    print(f"wrote {out} ({url})")


if __name__ == "__main__":
    main()
