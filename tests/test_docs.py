"""The README stays true to the code."""

from jacreg.config import reference_markdown

from .conftest import ROOT


def test_readme_config_table_matches_the_schema():
    # regenerate with: python -c "import jacreg.config as c; print(c.reference_markdown())"
    assert reference_markdown() in (ROOT / "README.md").read_text(encoding="utf-8")


def test_readme_starts_with_the_two_commands():
    head = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()[:6]
    assert any(line.startswith("make run") for line in head)
    assert any(line.startswith("make test") for line in head)
