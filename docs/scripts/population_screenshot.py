"""Screenshot of a cohort's report.html in a real headless browser (Chromium).

    python docs/scripts/population_screenshot.py COHORT_DIR docs/img/population_report.png

The page is rendered by ``chromium --headless`` (Debian package ``chromium``) at 1280 px
wide; the PNG is the whole page down to ``--height`` pixels.  Chromium's own decoding of the
embedded plots and thumbnails is the check that the self-contained page displays.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cohort", help="cohort folder holding report.html")
    p.add_argument("out", help="output PNG")
    p.add_argument("--height", type=int, default=4200)
    args = p.parse_args(argv)
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        sys.exit("no chromium on PATH (apt-get install chromium)")
    page = (Path(args.cohort) / "report.html").resolve()
    if not page.is_file():
        sys.exit(f"{page}: no report.html (run phantomgen population first)")
    out = Path(args.out).resolve()
    subprocess.run(
        [
            browser,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            f"--window-size=1280,{args.height}",
            f"--screenshot={out}",
            page.as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
