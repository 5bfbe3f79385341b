from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


@pytest.fixture
def paper_yaml() -> str:
    return (EXAMPLES / "paper_section4.yaml").read_text()
