"""The run report, OUT/index.html (``pipeline.write_report``): written by a real run, opened from file:// in headless
Chromium, driven over the DevTools protocol.

The run is a zero-step job (random tiny bundle, 2 prompts, the ~600-face UV creature of ``test_run_cli``): it writes a
complete folder (meshes, pictures, metrics with gates: one fails) without compiling an optimisation step. In the
browser: no console error or exception; every picture decodes; the viewers start only near the view and each canvas
draws the mesh (its centre is not background, its corners are); a drag on either view turns both cameras, as their
data attributes and both canvases' pixels show; with 9 prompts at most ``maxLive`` viewers hold WebGL contexts and
each still draws when scrolled to. Broken folders: the page names the missing or unreadable files and still works.

Chromium is Debian's ``chromium`` (``.ci/run`` installs it) or ``$POSEALIGN_CHROMIUM``; the browser tests skip, with
the reason, where none is found or it has no WebGL. CDP runs over ``--remote-debugging-pipe`` (JSON messages ended
by NUL on fds 3 and 4), so nothing but the standard library is needed.
"""

from __future__ import annotations

import base64
import io
import json
import os
import queue
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_run_cli import SYSTEMS, args_for, build_bundle, write_uv_obj

from posealign_jax import pipeline as pl
from posealign_jax import run
from posealign_jax.pipeline import _job as job_module
from posealign_jax.pipeline import _report

ZERO_STEPS = ("--stage1-steps", "0", "--stage2-steps", "0")
CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome-headless-shell")
#: Headless Chromium with WebGL on a machine without a GPU: ANGLE on SwiftShader (its CPU Vulkan), which Chromium
#: only allows for WebGL with --enable-unsafe-swiftshader. --no-sandbox: CI runs as root.
FLAGS = ("--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=1100,900",
         "--force-device-scale-factor=1", "--hide-scrollbars", "--no-first-run", "--no-default-browser-check",
         "--disable-extensions", "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--mute-audio")
BACKGROUND = (245, 245, 242)  # viewer.js's clear colour, (0.96, 0.96, 0.95) in 8 bits
TIMEOUT_S = 30.0


def chromium_binary() -> str | None:
    given = os.environ.get("POSEALIGN_CHROMIUM")
    if given:
        return given
    return next((path for path in map(shutil.which, CANDIDATES) if path), None)


class Browser:
    """Chromium over the DevTools protocol on a pipe: ``call`` sends a command and waits for its answer; every event
    that arrives meanwhile is kept in ``events`` (console messages, exceptions, log entries)."""

    def __init__(self, binary: str, log: Path):
        to_browser_r, to_browser_w = os.pipe()
        from_browser_r, from_browser_w = os.pipe()
        self.profile = tempfile.mkdtemp(prefix="posealign-chromium-")
        self.log = log
        # --remote-debugging-pipe reads commands on fd 3 and writes answers on fd 4 (bash: dash takes no fd above 9)
        cmd = ["bash", "-c", f'exec "$0" "$@" 3<&{to_browser_r} 4>&{from_browser_w}', binary, *FLAGS,
               f"--user-data-dir={self.profile}", "--remote-debugging-pipe", "about:blank"]
        with open(log, "wb") as err:
            self.proc = subprocess.Popen(cmd, pass_fds=(to_browser_r, from_browser_w), stdin=subprocess.DEVNULL,
                                         stdout=err, stderr=err)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._w = os.fdopen(to_browser_w, "wb", buffering=0)
        self._r = os.fdopen(from_browser_r, "rb", buffering=0)
        self._q: queue.Queue = queue.Queue()
        self.events: list[dict] = []
        self._id = 0
        threading.Thread(target=self._read, daemon=True).start()
        self.session = None

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = self._r.read(1 << 16)
            except OSError:  # closed by close()
                chunk = b""
            if not chunk:
                break
            buf += chunk
            *messages, buf = buf.split(b"\0")
            for m in messages:
                self._q.put(json.loads(m))
        self._q.put(None)

    def call(self, method: str, params: dict | None = None, *, session: bool = True, timeout: float = TIMEOUT_S) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session and self.session:
            msg["sessionId"] = self.session
        self._w.write(json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            try:
                answer = self._q.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                raise TimeoutError(f"{method}: no answer in {timeout} s; chromium's log: {self.log_tail()}") from None
            if answer is None:
                raise RuntimeError(f"{method}: chromium closed the pipe; its log: {self.log_tail()}")
            if answer.get("id") == self._id:
                if "error" in answer:
                    raise RuntimeError(f"{method}: {answer['error']}")
                return answer["result"]
            self.events.append(answer)

    def log_tail(self, n: int = 2000) -> str:
        try:
            return self.log.read_text(errors="replace")[-n:]
        except OSError:
            return "(none)"

    def open_tab(self) -> None:
        target = self.call("Target.createTarget", {"url": "about:blank"}, session=False)["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True}, session=False)["sessionId"]
        for domain in ("Runtime", "Log", "Page"):
            self.call(f"{domain}.enable")

    def js(self, expression: str, *, timeout: float = TIMEOUT_S):
        """The value of a JS expression (a promise is awaited); a JS exception fails the test."""
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True},
                      timeout=timeout)
        if "exceptionDetails" in r:
            raise AssertionError(f"{expression[:80]}...: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait(self, expression: str, what: str, *, timeout: float = TIMEOUT_S):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.js(expression)
            if value:
                return value
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}; errors: {self.errors()}")

    def goto(self, path: Path) -> None:
        self.events.clear()
        self.call("Page.navigate", {"url": path.resolve().as_uri()})
        self.wait("document.readyState === 'complete' && !!window.POSEALIGN_REPORT", "the page and viewer.js to load")

    def frames(self, n: int = 3) -> None:
        """Wait ``n`` animation frames (the viewers draw in requestAnimationFrame)."""
        self.js(f"new Promise(r => {{ let k = {n}; const f = () => --k ? requestAnimationFrame(f) : r(1); requestAnimationFrame(f); }})")

    def screenshot(self, *, full_page: bool = False) -> Image.Image:
        params = {"format": "png", "captureBeyondViewport": full_page}
        if full_page:
            w, h = self.js("[document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
            params["clip"] = {"x": 0, "y": 0, "width": w, "height": h, "scale": 1}
        data = self.call("Page.captureScreenshot", params)["data"]
        return Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")

    def drag(self, x: float, y: float, dx: float, dy: float, steps: int = 6) -> None:
        """A left-button drag from (x, y) by (dx, dy) CSS pixels, as a person's mouse would send it."""
        def mouse(kind, px, py, **extra):
            self.call("Input.dispatchMouseEvent", {"type": kind, "x": px, "y": py, "button": "left", **extra})

        mouse("mouseMoved", x, y, buttons=0)
        mouse("mousePressed", x, y, buttons=1, clickCount=1)
        for k in range(1, steps + 1):
            mouse("mouseMoved", x + dx * k / steps, y + dy * k / steps, buttons=1)
        mouse("mouseReleased", x + dx, y + dy, buttons=0, clickCount=1)

    def errors(self) -> list[str]:
        """Console errors and assertions, uncaught exceptions and log entries of level error since the last page."""
        out = []
        for e in self.events:
            method, p = e.get("method"), e.get("params", {})
            if method == "Runtime.exceptionThrown":
                d = p.get("exceptionDetails", {})
                out.append(f"exception: {d.get('exception', {}).get('description') or d.get('text')}")
            elif method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append("console." + p["type"] + ": " + " ".join(str(a.get("value", a.get("description"))) for a in p.get("args", [])))
            elif method == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append(f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}")
        return out

    def close(self) -> None:
        try:
            self.call("Browser.close", session=False, timeout=5)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for f in (self._w, self._r):
            try:
                f.close()
            except OSError:
                pass
        shutil.rmtree(self.profile, ignore_errors=True)


# --- fixtures -----------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A random tiny bundle, the UV creature and a zero-step run folder of 2 prompts, written by ``run``."""
    root = tmp_path_factory.mktemp("report")
    bundle, mesh = build_bundle(root / "bundle"), write_uv_obj(root / "creature.obj")
    out = root / "run"
    assert run.main(args_for(bundle, mesh, out, *ZERO_STEPS), systems=SYSTEMS) == 0
    return {"bundle": bundle, "mesh": mesh, "run": out, "root": root}


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    binary = chromium_binary()
    if binary is None:
        pytest.skip(f"no Chromium binary found ({', '.join(CANDIDATES)} on PATH, or $POSEALIGN_CHROMIUM); "
                    "`apt-get install chromium` (as .ci/run does) to run the browser tests")
    b = Browser(binary, tmp_path_factory.mktemp("chromium") / "chromium.log")
    try:
        b.open_tab()
        if not b.js("(() => { const c = document.createElement('canvas'); return !!(c.getContext('webgl2') || c.getContext('webgl')); })()"):
            pytest.skip(f"{binary} has no WebGL with {' '.join(FLAGS)}; its log: {b.log_tail(500)}")
        yield b
    finally:
        b.close()


# --- helpers ------------------------------------------------------------------------------------------------------------


def canvases(browser: Browser, viewer: int) -> list[dict]:
    """Viewport rectangles and camera attributes of viewer ``viewer``'s canvases (after scrolling it into view)."""
    return browser.js(f"""Array.from(document.querySelectorAll('.viewer')[{viewer}].querySelectorAll('canvas')).map(c => {{
        const r = c.getBoundingClientRect();
        return {{x: r.left, y: r.top, w: r.width, h: r.height, azimuth: Number(c.dataset.azimuth),
                 elevation: Number(c.dataset.elevation), draws: Number(c.dataset.draws || 0)}}; }})""")


def show(browser: Browser, viewer: int) -> list[dict]:
    """Scroll viewer ``viewer`` to the middle of the view, wait until both its canvases drew; their rectangles."""
    browser.js(f"document.querySelectorAll('.viewer')[{viewer}].scrollIntoView({{block: 'center'}}), 1")
    browser.wait(f"(() => {{ const v = document.querySelectorAll('.viewer')[{viewer}]; "
                 "return v.dataset.state === 'ready' && Array.from(v.querySelectorAll('canvas')).every(c => c.dataset.draws > 0) "
                 "|| v.dataset.state === 'error' && 'error: ' + v.dataset.error; })()", f"viewer {viewer} to draw")
    state = browser.js(f"document.querySelectorAll('.viewer')[{viewer}].dataset.state")
    assert state == "ready", browser.js(f"document.querySelectorAll('.viewer')[{viewer}].dataset.error")
    browser.frames()
    return canvases(browser, viewer)


def crop(shot: Image.Image, rect: dict) -> np.ndarray:
    x0, y0 = round(rect["x"]) + 2, round(rect["y"]) + 2  # inside the 1-px border
    return np.asarray(shot.crop((x0, y0, x0 + int(rect["w"]) - 4, y0 + int(rect["h"]) - 4)), np.int16)


def mesh_fraction(pixels: np.ndarray) -> tuple[float, float]:
    """(fraction of the centre third that is not background, fraction of the 6-px corner squares that is not)."""
    not_bg = (np.abs(pixels - np.asarray(BACKGROUND)) > 12).any(-1)
    h, w = not_bg.shape
    centre = not_bg[h // 3: 2 * h // 3, w // 3: 2 * w // 3].mean()
    corners = np.concatenate([not_bg[:6, :6], not_bg[:6, -6:], not_bg[-6:, :6], not_bg[-6:, -6:]]).mean()
    return float(centre), float(corners)


def decode_record(path: Path) -> dict:
    """The record a .mesh.js file assigns, its arrays decoded (the inverse of ``_report._mesh_script``)."""
    text = path.read_text(encoding="ascii")
    record = json.loads(text[text.index("= {") + 2: text.rindex(";")])
    record["V"] = np.frombuffer(base64.b64decode(record["v"]), "<f4").reshape(-1, 3)
    if record["f"] is not None:
        record["F"] = np.frombuffer(base64.b64decode(record["f"]), {"uint16": "<u2", "uint32": "<u4"}[record["index"]]).reshape(-1, 3)
    return record


# --- tests --------------------------------------------------------------------------------------------------------------


def test_the_run_writes_the_report_with_its_meshes_gates_and_pictures(files, monkeypatch, capsys):
    out = files["run"]
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "<script>" not in page and "http://" not in page and "https://" not in page  # no inline code, no network
    for name in ("viewer.js", "report.css", "_source.mesh.js", "a_giraffe.mesh.js", "a_pig.mesh.js"):
        assert (out / "_report" / name).is_file(), name
    source_v, source_f = _report.read_obj(out / "source.obj")
    src = decode_record(out / "_report" / "_source.mesh.js")
    np.testing.assert_array_equal(src["F"], source_f)
    np.testing.assert_allclose(src["V"], source_v, rtol=1e-6, atol=1e-6)  # float32 of the file's positions
    assert (src["vertices"], src["faces"], src["index"]) == (len(source_v), len(source_f), "uint16")
    for slug in ("a_giraffe", "a_pig"):
        rec = decode_record(out / "_report" / f"{slug}.mesh.js")
        V, F = _report.read_obj(out / slug / "mesh.obj")
        assert rec["f"] is None and rec["faces_of"] == "_source" and rec["faces"] == len(F)  # the source's faces, shared
        np.testing.assert_array_equal(F, source_f)
        np.testing.assert_allclose(rec["V"], V, rtol=1e-6, atol=1e-6)
        for name in ("renders.png", "turntable.gif", "loss.png"):
            assert f'src="{slug}/{name}"' in page
        gates = json.loads((out / slug / "metrics.json").read_text())["gates"]
        for key in ("aspect", "self_intersection", "volume", "clean"):
            assert f'data-gate="{key}" data-pass="{str(gates[key]).lower()}"' in page, (slug, key)
    assert "data-pass=\"false\"" in page and "data-pass=\"true\"" in page  # this run has a failing gate and passing ones
    # --overwrite accepts a run folder with its report (the report is the run's own), and a report that cannot be
    # written only warns: the run's outputs are complete and it exits 0
    again = files["root"] / "again"
    shutil.copytree(out, again)

    def broken(out_dir):
        raise OSError("disk full")

    monkeypatch.setattr(job_module, "write_report", broken)
    capsys.readouterr()
    assert run.main(args_for(files["bundle"], files["mesh"], again, *ZERO_STEPS, "--overwrite"), systems=SYSTEMS) == 0
    warned = [line for line in capsys.readouterr().err.splitlines() if "could not be written (OSError: disk full)" in line]
    assert len(warned) == 1 and warned[0].startswith("run: warning:")  # one line, as the command line prints warnings
    monkeypatch.undo()
    assert not (again / "index.html").exists() and not (again / "_report").exists()  # replaced by the run, not rewritten
    assert json.loads((again / "config.json").read_text())["status"] == "done" and (again / "a_pig" / "mesh.obj").is_file()
    assert pl.write_report(again) == again / "index.html"  # an old folder gets its page afterwards


def test_a_broken_folder_gets_a_page_that_names_what_is_missing(files, tmp_path):
    out = tmp_path / "broken"
    shutil.copytree(files["run"], out)
    (out / "a_pig" / "turntable.gif").unlink()
    data = (out / "a_giraffe" / "renders.png").read_bytes()
    (out / "a_giraffe" / "renders.png").write_bytes(data[: len(data) // 3])  # truncated
    (out / "a_pig" / "metrics.json").write_text("{ not json")
    (out / "a_giraffe" / "mesh.obj").write_text("v 0 0 0\nf 1 2 3\n")  # an index outside the file
    shutil.rmtree(out / "_report")
    (out / "index.html").unlink()
    page = pl.write_report(out).read_text(encoding="utf-8")
    assert 'src="a_pig/turntable.gif"' not in page and "turntable.gif: missing" in page
    assert 'src="a_giraffe/renders.png"' not in page and "renders.png: unreadable" in page
    assert "metrics.json: unreadable" in page and "mesh.obj: unreadable" in page and "outside the file" in page
    assert not (out / "_report" / "a_giraffe.mesh.js").exists() and (out / "_report" / "a_pig.mesh.js").is_file()
    # without config.json the prompts are the folders that hold outputs
    (out / "config.json").unlink()
    page = pl.write_report(out).read_text(encoding="utf-8")
    assert "config.json: missing" in page and 'data-slug="a_giraffe"' in page and 'data-slug="a_pig"' in page
    assert "“a giraffe”" in page  # from its metrics.json
    with pytest.raises(ValueError, match="not a folder"):
        pl.write_report(out / "a_pig" / "mesh.obj")


def test_read_obj_reads_what_run_writes_and_any_obj_line_by_line(tmp_path):
    quad = tmp_path / "quad.obj"
    quad.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0 0.5 0.5 0.5\nvt 0 0\nf 1/1 2/1 3/1 4/1\nf -4 -3 -2\n")
    V, F = _report.read_obj(quad)  # a coloured vertex, a quad (fanned), relative indices
    np.testing.assert_array_equal(V, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(F, [[0, 1, 2], [0, 2, 3], [0, 1, 2]])
    for text, match in (("v 0 0 0\nv 1 0 0\nv 1 1 0\nf 0 1 2\n", "line 4: OBJ indices start at 1"),
                        ("v 0 0 0\nv 1 0\nf 1 2 3\n", "line 2: bad vertex"),
                        ("v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 4\n", "face 0 indexes a vertex outside the file's 3"),
                        ("v 0 0 0\nv 1 0 0\nv 1 nan 0\nf 1 2 3\n", "non-finite"), ("v 0 0 0\n", "no faces")):
        quad.write_text(text)
        with pytest.raises(ValueError, match=match):
            _report.read_obj(quad)


def test_the_page_in_chromium_draws_both_meshes_and_one_drag_turns_both(files, browser, tmp_path):
    page = files["run"] / "index.html"
    browser.goto(page)
    n_viewers = browser.js("document.querySelectorAll('.viewer').length")
    assert n_viewers == 2
    # lazy: the second prompt's viewer is far below the fold, so no context and no mesh script yet
    assert browser.js("document.querySelectorAll('.viewer')[1].dataset.state") == "idle"
    assert browser.js("document.querySelectorAll('script[src$=\".mesh.js\"]').length") <= 2  # source + one prompt
    for v in range(n_viewers):
        rects = show(browser, v)
        browser.wait(f"Array.from(document.querySelectorAll('.prompt')[{v}].querySelectorAll('img')).every(i => i.complete)",
                     f"prompt {v}'s pictures to load")
        shot = browser.screenshot()
        for side, rect in zip(("source", "final"), rects):
            assert (rect["azimuth"], rect["elevation"]) == (30.0, 20.0), rect  # the renders' first view
            centre, corners = mesh_fraction(crop(shot, rect))
            assert centre > 0.3 and corners == 0.0, (v, side, centre, corners)  # the mesh, normalised into the view
    images = browser.js("Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, i.naturalWidth])")
    assert len(images) == 3 * n_viewers and all(ok and w > 0 for _, ok, w in images), images

    # a drag on either view turns both cameras: 0.5° per pixel, right = azimuth down, down = elevation up
    expected = (30.0, 20.0)
    for drag_side in (0, 1):
        rects = show(browser, 0)
        before = browser.screenshot()
        r = rects[drag_side]
        browser.drag(r["x"] + r["w"] / 2, r["y"] + r["h"] / 2, 90, 30)
        browser.frames()
        expected = ((expected[0] - 45.0) % 360.0, expected[1] + 15.0)
        after_rects = canvases(browser, 0)
        after = browser.screenshot()
        for side, (r0, r1) in enumerate(zip(rects, after_rects)):
            assert (r1["azimuth"], r1["elevation"]) == pytest.approx(expected, abs=1e-3), (drag_side, side, r1)
            assert r1["draws"] > r0["draws"], (drag_side, side)
            changed = (np.abs(crop(after, r1) - crop(before, r0)) > 12).any(-1).mean()
            assert changed > 0.02, (drag_side, side, changed)  # the picture turned, not only the numbers
        assert browser.js("[document.querySelectorAll('.viewer')[1].dataset.azimuth]") == ["30.000"]  # other prompt: its own camera
    browser.js("window.scrollTo(0, 0), 1")
    browser.screenshot(full_page=True).save(tmp_path / "report.png")
    assert browser.errors() == [], browser.errors()


def test_many_prompts_keep_few_webgl_contexts_and_a_broken_folder_still_works(files, browser, tmp_path):
    """9 prompts (18 canvases, past Chromium's 16 live WebGL contexts): scrolling through, at most maxLive viewers hold
    contexts and each draws when it is in view; a missing final mesh leaves the source's view working."""
    out = tmp_path / "many"
    shutil.copytree(files["run"], out)
    cfg = json.loads((out / "config.json").read_text())
    n = 9
    cfg["prompts"] = [{"text": f"a pig {k}", "slug": f"a_pig_{k}", "index": k} for k in range(n)]
    for k in range(n):
        shutil.copytree(out / "a_pig", out / f"a_pig_{k}")
    (out / "config.json").write_text(json.dumps(cfg))
    (out / f"a_pig_{n - 1}" / "mesh.obj").unlink()
    (out / f"a_pig_{n - 1}" / "loss.png").write_bytes(b"not a png")
    pl.write_report(out)
    browser.goto(out / "index.html")
    max_live = browser.js("POSEALIGN_REPORT.maxLive")
    assert 2 * max_live <= 16
    for v in range(n):
        rects = show(browser, v)
        assert browser.js("POSEALIGN_REPORT.live()") <= max_live
        shot = browser.screenshot()
        assert len(rects) == (1 if v == n - 1 else 2)  # the last prompt's final mesh is missing: its view says so
        for rect in rects:
            centre, corners = mesh_fraction(crop(shot, rect))
            assert centre > 0.3 and corners == 0.0, (v, centre, corners)
    states = browser.js("Array.from(document.querySelectorAll('.viewer')).map(v => v.dataset.state)")
    assert states.count("ready") <= max_live and "error" not in states, states
    assert browser.js(f"document.querySelectorAll('.prompt')[{n - 1}].querySelectorAll('.missing').length") == 2
    # back to the first viewer: it was released, and starts again
    assert states[0] == "idle"
    show(browser, 0)
    assert browser.errors() == [], browser.errors()


def test_without_webgl2_the_viewer_draws_with_webgl1(files, browser):
    """Browsers without WebGL 2 get the WebGL 1 shaders (standard derivatives; 16-bit indices here)."""
    script = browser.call("Page.addScriptToEvaluateOnNewDocument", {"source": """
        window.__contexts = [];
        const getContext = HTMLCanvasElement.prototype.getContext;
        HTMLCanvasElement.prototype.getContext = function (type, options) {
          window.__contexts.push(type);
          return type === 'webgl2' ? null : getContext.call(this, type, options);
        };"""})["identifier"]
    try:
        browser.goto(files["run"] / "index.html")
        rects = show(browser, 0)
        assert browser.js("window.__contexts") == ["webgl2", "webgl"] * 2
        shot = browser.screenshot()
        for rect in rects:
            centre, corners = mesh_fraction(crop(shot, rect))
            assert centre > 0.3 and corners == 0.0, (centre, corners)
        assert browser.errors() == [], browser.errors()
    finally:
        browser.call("Page.removeScriptToEvaluateOnNewDocument", {"identifier": script})
