"""The report in a real headless Chromium (issue 17 item 13): the page renders, every image
loads, no console error, no network request, the screenshot is not blank, and the page says
what it was made from. Debian's `chromium`: the test installs it when absent (root, apt-get),
and is skipped with the reason if it cannot."""

import base64
import json
import os
import shutil
import subprocess
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def chromium():
    path = shutil.which("chromium")
    if path is None and shutil.which("apt-get") and os.geteuid() == 0:
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for cmd in (["apt-get", "install", "-y", "-qq", "chromium"], ["apt-get", "update", "-qq"],
                    ["apt-get", "install", "-y", "-qq", "chromium"]):
            subprocess.run(cmd, capture_output=True, env=env, timeout=900)
            path = shutil.which("chromium")
            if path:
                break
    if path is None:
        pytest.skip("needs Debian's chromium (apt-get install chromium), which is absent and could not be "
                    "installed here (not root, no apt-get, or no package index)")
    return path


class Browser:
    """Chromium's DevTools protocol over --remote-debugging-pipe (fd 3 in, fd 4 out; NUL-framed JSON)."""

    def __init__(self, exe, profile):
        cmd_r, self.cmd_w = os.pipe()
        self.out_r, out_w = os.pipe()

        def fds():
            os.dup2(cmd_r, 3)
            os.dup2(out_w, 4)

        self.proc = subprocess.Popen(
            [exe, "--headless", "--no-sandbox", "--disable-gpu", "--remote-debugging-pipe", "--no-first-run",
             f"--user-data-dir={profile}", "--window-size=1280,2400", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=fds, close_fds=False)
        os.close(cmd_r)
        os.close(out_w)
        self.buf, self.next_id, self.events = b"", 0, []

    def send(self, method, session=None, **params):
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(self.cmd_w, json.dumps(msg).encode() + b"\0")
        return self.wait(lambda m: m.get("id") == self.next_id)

    def wait(self, match, timeout=60.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            while b"\0" in self.buf:
                raw, self.buf = self.buf.split(b"\0", 1)
                m = json.loads(raw)
                if "method" in m:
                    self.events.append(m)
                if match(m):
                    if "error" in m:
                        raise RuntimeError(m["error"])
                    return m.get("result", m.get("params"))
            import select

            ready, _, _ = select.select([self.out_r], [], [], 1.0)
            if ready:
                chunk = os.read(self.out_r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed its pipe")
                self.buf += chunk
        raise TimeoutError("no answer from chromium")

    def close(self):
        try:
            os.write(self.cmd_w, json.dumps({"id": 0, "method": "Browser.close", "params": {}}).encode() + b"\0")
            self.proc.wait(timeout=20)
        except Exception:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def report(tmp_path_factory, examples_dir):
    w = tmp_path_factory.mktemp("browser") / ("w-with-a-long-name-" + "x" * 30)
    for args in (["slice", examples_dir / "inverted_pyramid.stl"], ["optimize", "--t-ref", "620C"],
                 ["run", "--closed-loop", "--t-ref", "620C", "--id", "a-closed-loop-run-with-a-rather-long-id-2026"]):
        res = runner.invoke(app, [*map(str, args), "--work", str(w)])
        assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["report", "--work", str(w)])
    assert res.exit_code == 0, res.output
    return w / "report" / "report.html"


def test_report_renders_in_headless_chromium(chromium, report, tmp_path):
    b = Browser(chromium, tmp_path / "profile")
    try:
        target = b.send("Target.createTarget", url="about:blank")["targetId"]
        session = b.send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Page", "Runtime", "Log", "Network"):
            b.send(f"{domain}.enable", session)
        b.send("Page.navigate", session, url=report.as_uri())
        b.wait(lambda m: m.get("method") == "Page.loadEventFired")
        images = json.loads(b.send("Runtime.evaluate", session, returnByValue=True, expression=(
            "JSON.stringify([...document.images].map(i => [i.complete, i.naturalWidth, i.naturalHeight]))"))["result"]["value"])
        text = b.send("Runtime.evaluate", session, returnByValue=True,
                      expression="document.body.innerText")["result"]["value"]
        shot = base64.b64decode(b.send("Page.captureScreenshot", session, format="png")["data"])
    finally:
        b.close()
    assert images and all(ok and w > 0 and h > 0 for ok, w, h in images), images
    errors = [e for e in b.events if e["method"] in ("Runtime.exceptionThrown", "Log.entryAdded")
              and (e["method"] == "Runtime.exceptionThrown" or e["params"]["entry"]["level"] == "error")]
    errors += [e for e in b.events if e["method"] == "Runtime.consoleAPICalled" and e["params"]["type"] == "error"]
    assert errors == []
    requests = [e["params"]["request"]["url"] for e in b.events if e["method"] == "Network.requestWillBeSent"]
    assert [u for u in requests if not u.startswith(("file:", "data:"))] == []
    for words in ("planner 0.1.0", "Made from", "Plan and runs", "plan (plan.json)", "seed", "layers.csv sha256"):
        assert words in text, words
    from io import BytesIO

    from PIL import Image

    pixels = np.asarray(Image.open(BytesIO(shot)).convert("L"), dtype=float)
    assert pixels.std() > 5 and len(np.unique(pixels)) > 16  # not blank


def test_no_label_is_cut_at_a_figure_edge(report):
    """Tight bounding boxes: nothing drawn touches the image's edge (a clipped label would)."""
    from PIL import Image

    for png in sorted(report.parent.glob("*.png")):
        a = np.asarray(Image.open(png).convert("L"), dtype=float)
        edges = np.concatenate([a[:2].ravel(), a[-2:].ravel(), a[:, :2].ravel(), a[:, -2:].ravel()])
        assert edges.min() > 200, png.name  # the background, white
