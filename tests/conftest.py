"""Shared test fixtures."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real data folder ``<repo>/../shared/data`` (a copy lies beside the clone in CI).

    Fails, never skips, when it is missing: the reader tests are meant to run on real data.
    """
    d = REPO.parent / "shared" / "data"
    if not (d / "lidc-idri-0001_chest_ct").is_dir():
        pytest.fail(f"real test data not found: expected {d} (../shared/data beside the repository "
                    f"clone) with lidc-idri-0001_chest_ct/, cptac-gbm_c3n-01192_head_ct/, "
                    f"dcm_qa_ct_ge_head_gantry_tilt/ and formats/", pytrace=False)
    return d


@pytest.fixture(scope="session")
def gl_ctx():
    """A headless OpenGL 3.3+ context through EGL (Mesa llvmpipe on CI). Never skips: no GL fails."""
    from mrviewer.context import create_context
    ctx = create_context(330)
    yield ctx
    ctx.release()
