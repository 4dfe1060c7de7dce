"""The docs site builds with `mkdocs build --strict`, and the README stays a short map into it.

--strict (with mkdocs.yml's `validation:` set to warn) turns every broken link, unknown anchor,
page missing from the nav and unresolvable `:::` reference into a failure. The build reads the
sources statically (mkdocstrings' griffe), so it imports nothing of the project.
"""

import os
import re
import subprocess
import sys

import pytest

from tests.paths import ROOT

README = ROOT / "README.md"
DOCS = ROOT / "docs"


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]')")
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        # not --quiet: it drops the warnings that --strict counts (a broken anchor passed)
        [sys.executable, "-m", "mkdocs", "build", "--strict",
         "-f", str(ROOT / "mkdocs.yml"), "-d", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    return out


def test_every_page_is_built(site):
    pages = sorted(p.relative_to(DOCS) for p in DOCS.rglob("*.md"))
    assert len(pages) >= 30
    for page in pages:
        html = page.with_suffix("") / "index.html" if page.name != "index.md" else \
            page.parent / "index.html"
        assert (site / html).is_file(), f"{page} was not built"


def test_api_reference_is_rendered_from_docstrings(site):
    page = (site / "reference" / "fusion" / "force" / "index.html").read_text()
    assert "ForceJumpDetector" in page and "detectable_jump" in page
    page = (site / "reference" / "device" / "index.html").read_text()
    assert "_on_configure" in page  # the hooks a backend implements are documented


def test_readme_is_a_short_map_into_the_docs():
    text = README.read_text()
    assert len(text.splitlines()) < 150
    assert "make run" in text and "make test" in text
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    local = [t for t in targets if not re.match(r"[a-z]+://", t)]
    assert any(t.startswith("docs/") and t.endswith(".md") for t in local)
    for t in local:
        assert (ROOT / t).exists(), f"README links to {t}, which does not exist"
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert images, "the README shows one picture"
    for img in images:
        assert (ROOT / img).stat().st_size < 200_000, f"{img} is larger than 200 KB"


def test_the_statuses_table_is_the_codes_table():
    """docs/summary.md lists every run status with the exit code vfd_hal/runtime/status.py
    gives it, and nothing else."""
    from vfd_hal.runtime.status import STATUSES

    text = (DOCS / "summary.md").read_text()
    rows = dict(re.findall(r"^\| `([a-z_]+)` \| (\d+|–) \|", text, flags=re.M))
    rows.pop("running", None)
    assert rows == {k: str(v[0]) for k, v in STATUSES.items()}


def test_every_page_is_in_the_nav():
    nav = (ROOT / "mkdocs.yml").read_text()
    for page in DOCS.rglob("*.md"):
        rel = page.relative_to(DOCS).as_posix()
        assert rel in nav, f"docs/{rel} is not in mkdocs.yml's nav"
