"""docs/api.md is the code's own docstrings: regenerated, it is the page committed."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_api_page_is_fresh():
    spec = importlib.util.spec_from_file_location(
        "api_page", ROOT / "experiments" / "docs" / "api_page.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--check"]) == 0, "docs/api.md is stale: run experiments/docs/api_page.py"
    text = (ROOT / "docs" / "api.md").read_text()
    for name in ("fit_prior", "check_demos", "soft_value_iteration", "DemoMapCNN", "from_toy_text"):
        assert f"**`{name}`**" in text
