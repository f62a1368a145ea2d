"""The report page (`eval --report`, `demo --out`): written, self-contained, and rendered by headless Chromium with
every image decoded and no console message."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ovaf_app.eval.oracle import QUERIES, make_scene, oracle_cache
from ovaf_app.field.features import features_path_for
from ovaf_app.field.io import save_header_only_field
from ovaf_app.perception.text import TextEncoder
from ovaf_app.scene.store import SceneStore

ROOT = Path(__file__).resolve().parents[1]

# Appended to a copy of the page: once loaded, draw every image into a canvas (a synchronous decode) and count its
# opaque pixels: every image of the page is opaque, a truncated one decodes only partly, a corrupt one not at all.
# What came out is kept in the DOM, which --dump-dom prints.
_CHECK = """<script>
window.addEventListener('load', () => {
  const images = [...document.images].map(i => {
    const r = {alt: i.alt, w: i.naturalWidth, h: i.naturalHeight, opaque: 0};
    try {
      const c = document.createElement('canvas');
      c.width = i.naturalWidth; c.height = i.naturalHeight;
      const ctx = c.getContext('2d');
      ctx.drawImage(i, 0, 0);
      const d = ctx.getImageData(0, 0, c.width, c.height).data;
      let n = 0;
      for (let k = 3; k < d.length; k += 4) n += d[k] === 255;
      r.opaque = n / (c.width * c.height);
    } catch (e) { r.error = String(e); }
    return r;
  });
  const pre = document.createElement('pre');
  pre.id = 'ovaf-check';
  pre.textContent = JSON.stringify({images, sections: document.querySelectorAll('h2').length,
                                    rows: document.querySelectorAll('table tr').length});
  document.body.appendChild(pre);
});
</script>"""


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is missing (packaging/apt-packages.txt installs it)")
        pytest.skip("chromium not installed")
    return exe


def open_in_chromium(page: Path, tmp_path: Path) -> tuple[dict, list[str]]:
    """(what the check script saw, console messages) of `page` loaded in headless Chromium."""
    html = page.read_text(encoding="utf-8")
    assert html.rstrip().endswith("</body></html>")
    probe = tmp_path / "probe.html"
    probe.write_text(html.replace("</body></html>", _CHECK + "</body></html>"), encoding="utf-8")
    cmd = [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=0",
           "--no-first-run", f"--user-data-dir={tmp_path / 'chromium-profile'}",
           "--dump-dom", probe.as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = re.search(r'<pre id="ovaf-check">(.*?)</pre>', proc.stdout, re.S)
    assert m, "the check script did not run: " + proc.stderr[-2000:]
    seen = json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&").replace("&lt;", "<").replace("&gt;", ">"))
    console = [ln for ln in proc.stderr.splitlines() if ":CONSOLE" in ln]
    return seen, console


@pytest.fixture(scope="module")
def oracle(tmp_path_factory):
    d = tmp_path_factory.mktemp("oracle")
    store = SceneStore(make_scene(d / "scene"))
    cache = oracle_cache(store, TextEncoder.load(None), noise=0.03)
    field = save_header_only_field(d / "oracle.ovaf", {"scene_fingerprint": store.fingerprint})
    cache.save(features_path_for(field))
    return store, field


def _egl_ok() -> bool:
    from ovaf_app.errors import OvafError
    from ovaf_app.render import offscreen

    try:
        offscreen.probe_egl()
        return True
    except OvafError:
        return False


def test_eval_report_renders_in_chromium_with_every_image_and_no_console_message(tmp_path, oracle):
    store, field = oracle
    out = tmp_path / "report.html"
    cmd = [sys.executable, str(ROOT / "app.py"), "--threads", "1", "eval", str(store.path), "--field", str(field),
           "--report", str(out), "--json", str(tmp_path / "eval.json")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    html = out.read_text(encoding="utf-8")
    # Self-contained: nothing fetched from anywhere, no scripts of its own.
    assert not re.search(r'(src|href)="(?!data:|#)', html) and "<script" not in html
    ev = json.loads((tmp_path / "eval.json").read_text())
    seen, console = open_in_chromium(out, tmp_path)
    assert console == [], console
    n = len(QUERIES)
    pictures = n + 1 if _egl_ok() else 0  # the overview and one answer each (headless EGL here)
    assert len(seen["images"]) == n + pictures   # + a histogram per query
    assert all(im["opaque"] == 1 and im["w"] > 0 and im["h"] > 0 for im in seen["images"]), seen["images"]
    assert sum(im["alt"] == "similarity histogram" for im in seen["images"]) == n
    assert seen["sections"] == 2 + n and seen["rows"] >= 2 + (n + 1)
    for q in ev["queries"]:
        assert q["query"] in html
        assert f'{100 * q["iou"]:.1f}' in html   # its IoU in the summary and its section
    assert html.count('class="hit"') + html.count('class="miss"') == 2 * 2 * n   # region + target, table + section
    assert f'{ev["mIoU"]:.1f}' in html
