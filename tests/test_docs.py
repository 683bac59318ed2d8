"""The README and docs/ as a newcomer meets them: the landing page's shape, every relative link and
picture there, and the README's Python example runs."""

import re
from pathlib import Path

import pytest
from helpers import import_module, require_module

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def relative_links(page: Path):
    """(target path, anchor) of every Markdown link or image of ``page`` that is not a URL."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)  # code blocks hold no links
    for target in LINK.findall(text):
        if not re.match(r"(https?|mailto):", target):
            path, _, anchor = target.partition("#")
            yield (page.parent / path).resolve() if path else page, anchor


def anchors(page: Path) -> set:
    """GitHub's anchors of a page's headings: lower case, punctuation dropped, spaces to dashes."""
    headings = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", page.read_text(), flags=re.S), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    for target, anchor in relative_links(page):
        assert target.exists(), f"{page.name} links to {target}, which does not exist"
        if anchor and target.suffix == ".md":
            assert anchor in anchors(target), f"{page.name} links to #{anchor}, not a heading of {target.name}"


def test_readme_is_a_landing_page():
    """At most about 150 lines, the quickstart first with its two commands, a picture, the
    documentation table linking every hand-written page."""
    text = (ROOT / "README.md").read_text()
    headings = re.findall(r"^## (.+)$", text, flags=re.M)
    assert len(text.splitlines()) <= 150 and headings[0] == "Quickstart"
    quickstart = text.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    assert "make demo" in quickstart and "make test" in quickstart
    assert "![" in text
    for page in ("method", "paper", "beyond_the_paper", "api", "cli", "benchmarks", "gallery", "design", "index"):
        assert f"(docs/{page}.md)" in text, page


def test_every_picture_in_the_docs_is_there_and_not_blank():
    require_module("matplotlib")
    from rpca_torch.render import is_blank

    pictures = {target for page in PAGES for target, _ in relative_links(page) if target.suffix == ".png"}
    assert len(pictures) >= 8
    blank = sorted(p.name for p in pictures if is_blank(p))
    assert not blank, blank


def test_the_readme_python_example_runs():
    block = re.search(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S).group(1)
    exec(compile(block, "README.md", "exec"), {})


def test_the_gallery_script_draws_every_picture(tmp_path):
    """benchmarks/gallery.py (what make docs runs) writes its page and a picture per shape plus the
    close-up, none blank; without CGAL (not in the test extra) the jet column is left out."""
    import os
    import subprocess
    import sys

    from helpers import DATA_DIR, data_path

    require_module("matplotlib")
    from rpca_torch.render import is_blank

    (
        data_path("meshes", "fandisk.obj"),
        data_path("punet_mc5k", "chair.xyz"),
        data_path("pointfilter", "fandisk_100K.npy"),
    )
    env = {**os.environ, "RPCA_TORCH_DATA": str(DATA_DIR)}
    subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "gallery.py"), "--output-dir", str(tmp_path)],
        check=True,
        env=env,
        cwd=ROOT / "benchmarks",
        capture_output=True,
    )
    pictures = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pictures == [
        "gallery_bunny.png",
        "gallery_chair.png",
        "gallery_fandisk.png",
        "gallery_fandisk_edge.png",
        "gallery_fandisk_pointfilter.png",
    ]
    assert not [name for name in pictures if is_blank(tmp_path / name)]
    page = (tmp_path / "gallery.md").read_text()
    assert all(f"({name})" in page for name in pictures)


def test_the_interop_snippets_run():
    """docs/coming_from.md's Python blocks that name what they need (``# needs: module``) run."""
    blocks = re.findall(
        r"```python\n# needs: (\w+)\n(.*?)```", (ROOT / "docs" / "coming_from.md").read_text(), flags=re.S
    )
    assert [needs for needs, _ in blocks] == ["torch_geometric", "open3d"]
    for needs, code in blocks:
        import_module(needs)
        exec(compile(code, f"coming_from.md ({needs})", "exec"), {})


def test_the_documentation_site_builds_without_a_warning(tmp_path):
    """mkdocs (strict: any warning fails) renders every page and the API reference from the docstrings."""
    import subprocess
    import sys

    require_module("mkdocs")
    require_module("mkdocstrings")
    build = [
        sys.executable,
        "-m",
        "mkdocs",
        "build",
        "--strict",
        "-f",
        str(ROOT / "mkdocs.yml"),
        "-d",
        str(tmp_path / "site"),
    ]
    done = subprocess.run(build, capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    reference = (tmp_path / "site" / "reference" / "index.html").read_text()
    assert all(name in reference for name in ("rpca_denoise", "RPCADenoiser", "DenoiseOptions", "estimate_normals"))
