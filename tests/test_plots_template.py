"""`dvc plots show` with the shipped template renders without the network."""

import re

from pidt import plots_template


def test_template_inlines_the_chart_libraries(tmp_path):
    path = plots_template.write_template(tmp_path / "offline.html")
    html = path.read_text()
    assert "{plot_divs}" in html and "{scripts}" not in html
    assert not re.search(r"<script[^>]+src=", html)  # nothing loaded from elsewhere
    assert "vegaEmbed" in html


def test_dvc_page_from_the_template_has_no_remote_scripts(tmp_path):
    from dvc_render import VegaRenderer
    from dvc_render.html import render_html

    points = [{"step": i, "loss": 1.0 / (i + 1), "rev": "workspace", "filename": "loss.tsv",
               "field": "loss"} for i in range(5)]
    renderer = VegaRenderer(points, "loss.tsv", x="step", y="loss")
    out = tmp_path / "index.html"
    render_html([renderer], out, html_template=str(plots_template.write_template(tmp_path / "t.html")))
    page = out.read_text()
    assert "vegaEmbed('#" in page
    # DVC's CDN script tags are gone (the bundle itself mentions URLs in strings only).
    assert not re.search(r"<script[^>]+src=", page)
