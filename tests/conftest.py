import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

# The real data: ../shared/data beside the repository, or FUSION_SHARED_DATA (.ci/run sets it when it
# runs the suite in a fresh clone elsewhere). A fresh user machine has neither: those tests skip.
SHARED_DATA = Path(
    os.environ.get("FUSION_SHARED_DATA") or Path(__file__).resolve().parents[1].parent / "shared" / "data"
)


@pytest.fixture
def shared_data():
    """../shared/data, or a skip with the reason when this machine has none."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} absent")
    return SHARED_DATA
