"""The report's HTML page in a real headless Chromium (Debian's `chromium` package).

It loads, shows the tables, images and videos, and the console stays free of errors.
A broken page checks that the console check can fail.
"""

import pytest
from chromium_cdp import Chromium, chromium_version, find_chromium

EXE = find_chromium()
pytestmark = pytest.mark.skipif(
    EXE is None, reason="chromium is not installed (Debian: `apt-get install chromium`); the browser test needs it"
)

CHECKS = {
    "ready": "document.readyState",
    "title": "document.title",
    "tables": "document.querySelectorAll('table.results').length",
    "rows": "Array.from(document.querySelectorAll('table.results')).map(t => t.tBodies[0].rows.length)",
    "main_cell": "document.querySelector('#langswitch tbody tr:nth-child(2) td:nth-child(1)').textContent",
    "images": "Array.from(document.images).map(i => [i.getAttribute('src'), i.complete && i.naturalWidth > 0, i.naturalWidth])",
    "images_visible": "Array.from(document.images).every(i => i.getBoundingClientRect().width > 100)",
    "videos": """(async () => {
        const vs = Array.from(document.querySelectorAll('video'));
        const t0 = Date.now();
        while (vs.some(v => v.readyState < 1 && !v.error) && Date.now() - t0 < 10000)
            await new Promise(r => setTimeout(r, 100));
        return vs.map(v => [v.getAttribute('src'), v.readyState, v.error ? v.error.code : null, v.videoWidth]);
    })()""",
}


def test_report_page_in_headless_chromium(synthetic_report, tmp_path):
    version = chromium_version(EXE)
    print(f"browser: {version}")
    with Chromium(EXE, tmp_path) as browser:
        res = browser.open((synthetic_report / "index.html").resolve().as_uri(), CHECKS)
    (synthetic_report / "screenshot.png").write_bytes(res.screenshot)
    c = res.checks
    assert res.console_errors == [], res.console_errors
    assert c["ready"] == "complete" and c["title"] == "Synthetic LangSwitch"
    assert c["tables"] == 7 and all(n >= 1 for n in c["rows"]), c["rows"]  # report.write_report's tables
    assert c["main_cell"] == "pi0"
    srcs = {src: ok for src, ok, _ in c["images"]}
    assert set(srcs) == {"timing.png", "restoration_by_family.png", "planning_vs_physical.png", "trigger_timing.png"}
    assert all(srcs.values()), c["images"]
    assert c["images_visible"]
    assert len(c["videos"]) == 3
    assert all(ready >= 1 and err is None and w == 64 for _, ready, err, w in c["videos"]), c["videos"]
    assert res.screenshot[:8] == b"\x89PNG\r\n\x1a\n" and len(res.screenshot) > 50_000


def test_console_check_catches_a_broken_page(tmp_path):
    page = tmp_path / "broken.html"
    page.write_text(
        '<!doctype html><html><head><link rel="icon" href="data:,"></head><body><img src="missing.png">'
        "<script>console.error('boom'); undefinedFunction();</script></body></html>"
    )
    with Chromium(EXE, tmp_path) as browser:
        res = browser.open(page.as_uri(), {"n": "document.images.length"})
    text = "\n".join(res.console_errors)
    assert "boom" in text and "undefinedFunction" in text
    assert "missing.png" in text or "ERR_FILE_NOT_FOUND" in text, text
