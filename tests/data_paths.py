"""Where the tests find real third-party files.

The small leeward sample (an Applanix SBET and its LAS points, 136 kB) is copied into the project
under tests/data/leeward with its README (source and licence). The large Leo VLP-16 drive (120 MB)
stays in the shared data beside the project folder (../shared/data/real); tests needing it skip,
saying so, when it is not there.
"""

from __future__ import annotations

from pathlib import Path

import pytest

LEEWARD = Path(__file__).resolve().parent / "data" / "leeward"
SHARED_REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
LEO_VLP16 = SHARED_REAL / "leo_vlp16"


def require(path: Path) -> Path:
    """``path`` when it exists; otherwise skip the calling test, naming what is missing."""
    if not path.exists():
        pytest.skip(f"{path} is not here: the shared real data belong beside the project folder "
                    f"(../shared/data/real)")
    return path
