"""docs/guide.md: every ```python block runs as written (each in a fresh namespace)."""

import re
from pathlib import Path

import pytest

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "guide.md"
BLOCKS = re.findall(r"^```python\n(.*?)^```", GUIDE.read_text(encoding="utf-8"), re.S | re.M)

pytestmark = pytest.mark.timeout(120)


def test_the_guide_has_the_examples_it_promises() -> None:
    text = "\n".join(BLOCKS)
    for needle in ("load_scenario(", "simulate(", "save_plot(", "FormationMPC(", "StubFleet(",
                   "Bridge("):
        assert needle in text, needle


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_guide_block_runs(index: int, capsys: pytest.CaptureFixture[str]) -> None:
    code = compile(BLOCKS[index], f"{GUIDE.name}[block {index}]", "exec")
    exec(code, {"__name__": f"guide_block_{index}"})  # the documentation's own code
    assert capsys.readouterr().out  # every example prints what it shows
