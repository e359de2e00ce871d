"""The report opened in headless Chromium: a screenshot shows its figures (runs where Chromium is)."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from mergeirl.report import report_run

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium is not installed")]


def _screenshot(html, png, profile, height=4000):
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", "--disable-dev-shm-usage", f"--user-data-dir={profile}",
           f"--screenshot={png}", f"--window-size=1280,{height}", "--hide-scrollbars",
           html.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert png.exists(), f"no screenshot (exit {proc.returncode}): {proc.stderr[-2000:]}"


def test_screenshot_shows_the_figures(tmp_path, make_synthetic_run):
    from matplotlib.image import imread

    run = tmp_path / "run"
    run.mkdir()
    make_synthetic_run(run)
    html = report_run(run, progress=False)
    png = tmp_path / "shot.png"
    _screenshot(html, png, tmp_path / "profile")
    img = imread(png)[..., :3]
    assert img.shape[0] >= 3000 and img.shape[1] >= 1200
    # The heatmaps are viridis (coloured, not grey): a page whose images failed to load
    # would be white text and tables only.
    chroma = img.max(axis=2) - img.min(axis=2)
    coloured = float(np.mean(chroma > 0.25))
    non_white = float(np.mean(img.min(axis=2) < 0.9))
    assert coloured > 0.05, f"only {coloured:.3f} of the screenshot is coloured"
    assert non_white > 0.1 and img.std() > 0.1

    # the same page with the images removed is almost colourless: the test can fail
    bare = tmp_path / "bare.html"
    text = html.read_text()
    import re

    bare.write_text(re.sub(r'<img [^>]*>', "", text))
    png2 = tmp_path / "bare.png"
    _screenshot(bare, png2, tmp_path / "profile2")
    img2 = imread(png2)[..., :3]
    assert float(np.mean((img2.max(axis=2) - img2.min(axis=2)) > 0.25)) < 0.01
