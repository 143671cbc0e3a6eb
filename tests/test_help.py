"""``jacreg --help`` names the workflow keys, and each one it names is a real config key."""

from click.testing import CliRunner

from jacreg.cli import main
from jacreg.config import resolve


def test_help_lists_the_workflow_keys_of_the_schema():
    text = CliRunner().invoke(main, ["--help"]).output
    keys = ["prealign", "reference_mask", "matching_mask", "optimize.similarity", "method"]
    config = resolve({}).model_dump()
    for key in keys:
        assert f"  {key}" in text
        section, _, name = key.rpartition(".")
        assert name in (config[section] if section else config)
    assert "simpleitk-bspline" in text and "auto" in text
