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


def pytest_report_header(config):
    """Name the GL the pixel tests run on (tolerances are stated for Mesa 22 and Mesa 25)."""
    try:
        from mrviewer.context import create_context, gl_info
        ctx = create_context(330)
        info = gl_info(ctx)
        ctx.release()
        return f"GL: {info['GL_RENDERER']} / {info['GL_VERSION']}"
    except Exception as exc:          # the gl_ctx fixture fails the GL tests with the full message
        return f"GL: unavailable ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"


@pytest.fixture(scope="session")
def gl_ctx():
    """A headless OpenGL 3.3+ context through EGL (Mesa llvmpipe on CI). Never skips: no GL fails."""
    from mrviewer.context import create_context
    ctx = create_context(330)
    yield ctx
    ctx.release()
