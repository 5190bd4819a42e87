"""The README's two commands, the CI entry point, and the links of the documentation."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md")), ROOT / "examples" / "README.md"]

# [text](target) with a target that is not a URL or a bare anchor.
_LINK = re.compile(r"\[[^\]]*\]\((?!https?://|#)([^)\s]+)\)")


def test_readme_shows_the_two_commands_first_and_ci_runs_the_second():
    readme = (ROOT / "README.md").read_text()
    first_block = readme.split("```bash\n", 1)[1].split("```", 1)[0]
    commands = [line.split("#")[0].strip() for line in first_block.splitlines()]
    assert commands == ["./scripts/bootstrap.sh demo", "./scripts/bootstrap.sh test"]
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")]
    assert ci[-1] == "exec ./scripts/bootstrap.sh test"


def test_bootstrap_without_a_command_prints_its_usage_and_installs_nothing(tmp_path):
    script = ROOT / "scripts" / "bootstrap.sh"
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    r = subprocess.run(["bash", str(script)], capture_output=True, text=True, stdin=subprocess.DEVNULL)
    assert r.returncode == 2
    assert r.stdout == ""
    assert r.stderr.startswith("usage: ") and "demo|test|setup" in r.stderr


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_inside_the_repository_at_existing_files(doc):
    for target in _LINK.findall(doc.read_text()):
        path = (doc.parent / target.split("#")[0]).resolve()
        assert path.is_relative_to(ROOT), f"{doc.name}: link {target} leaves the repository"
        assert path.exists(), f"{doc.name}: link {target} points at nothing"


def _anchors(doc: Path) -> set[str]:
    """The anchors of a Markdown file's headings, as GitHub makes them (outside code blocks)."""
    anchors, fenced = set(), False
    for line in doc.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        m = None if fenced else re.match(r"#+\s+(.*)", line)
        if m:
            anchors.add(re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-"))
    return anchors


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_to_a_section_name_a_heading_that_exists(doc):
    for target in re.findall(r"\[[^\]]*\]\((?!https?://)([^)\s]*#[^)\s]+)\)", doc.read_text()):
        file, anchor = target.split("#", 1)
        path = (doc.parent / file).resolve() if file else doc
        if path.suffix == ".md":
            assert anchor in _anchors(path), f"{doc.name}: link {target} names no heading"


def test_readme_is_short_and_for_users():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 300
    sections = re.findall(r"^## (.+)$", readme, flags=re.M)
    for want in ("Install", "Commands", "Accuracy", "Speed", "Python API", "Limitations"):
        assert want in sections, want
    # One accuracy table and one speed table; the other CPUs' tables live in docs/benchmarks.md.
    body = lambda name: readme.split(f"\n## {name}\n", 1)[1].split("\n## ", 1)[0]  # noqa: E731
    assert body("Accuracy").count("\n| --- ") == 1 and body("Speed").count("\n| --- ") == 1
    assert "docs/benchmarks.md" in body("Speed")
    benchmarks = (ROOT / "docs" / "benchmarks.md").read_text()
    for cpu in ("**Intel Xeon (Sapphire Rapids class), 2 cores**", "**AMD EPYC (Zen 5, CPU family 26), 2 cores**"):
        assert cpu in benchmarks and cpu not in readme
