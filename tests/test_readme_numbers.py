"""Issue 12.6: the README quotes docs/results.md (written by `make numbers`) exactly."""

from __future__ import annotations

from pathlib import Path

from magheading.numbers import SECTIONS, block, blocks

ROOT = Path(__file__).resolve().parents[1]
# the README must quote at least these (the numbers it used to type by hand)
REQUIRED = ("demo", "true-heading", "seeds", "campaign")


def test_results_file_has_every_required_section():
    res = blocks((ROOT / "docs" / "results.md").read_text(encoding="utf-8"))
    assert set(REQUIRED) <= set(res), sorted(res)
    assert set(res) <= set(SECTIONS)
    for name, body in res.items():
        assert "Command: `" in body, f"section {name} does not say which command produced it"
    assert (ROOT / "docs" / "results.json").exists()


def test_readme_tables_equal_the_generated_ones():
    res = blocks((ROOT / "docs" / "results.md").read_text(encoding="utf-8"))
    readme = blocks((ROOT / "README.md").read_text(encoding="utf-8"))
    assert set(REQUIRED) <= set(readme), f"README quotes only {sorted(readme)}"
    for name, body in readme.items():
        assert name in res, f"README quotes a block '{name}' that make numbers does not write"
        assert body == res[name], (f"README block '{name}' differs from docs/results.md: run "
                                   "`make numbers` and copy the block")


def test_block_markers_round_trip():
    text = "a\n" + block("demo", "| x |\n") + "\nb\n" + block("seeds", "y")
    assert blocks(text) == {"demo": "| x |\n", "seeds": "y\n"}
