"""An offline HTML template for `dvc plots show`.

DVC's default page loads Vega, Vega-Lite and Vega-Embed from a CDN, so the
learning curves stay blank on a machine without internet.  This writes a
template with those libraries inlined (from the vl-convert-python package,
which bundles them) and no `{scripts}` placeholder, so DVC adds no remote
script tags.  Run once after installing:

    python -m pidt.plots_template          # writes .dvc/plots/offline.html
    dvc plots show                         # .dvc/config points at it

The file is generated, not committed: it is ~1 MB of third-party JavaScript.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_PATH = Path(".dvc/plots/offline.html")


def template_html() -> str:
    import vl_convert

    bundle = vl_convert.javascript_bundle()
    if "{plot_divs}" in bundle:  # would be replaced by DVC
        raise RuntimeError("the JavaScript bundle contains DVC's placeholder text")
    return ("<!DOCTYPE html>\n<html>\n<head>\n<meta charset=\"utf-8\">\n<title>pidt plots</title>\n"
            f"<script type=\"text/javascript\">\n{bundle}\n</script>\n"
            "<style>body{font-family:sans-serif} .vega-embed{margin:1em}</style>\n</head>\n"
            "<body>\n{plot_divs}\n</body>\n</html>\n")


def write_template(path: str | Path = DEFAULT_PATH) -> Path:
    from pidt.io import atomic_write

    path = Path(path)
    with atomic_write(path) as f:
        f.write(template_html())
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=DEFAULT_PATH)
    args = ap.parse_args(argv)
    print(f"wrote {write_template(args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
