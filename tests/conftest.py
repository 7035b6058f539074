"""Shared test fixtures."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: The real series the data tests read, in ``<repo>/../shared/data`` (README, "Test data").
REAL_DATA = {
    "lidc-idri-0001_chest_ct": "TCIA LIDC-IDRI, patient LIDC-IDRI-0001, chest CT series (133 slices)",
    "cptac-gbm_c3n-01192_head_ct": "TCIA CPTAC-GBM, patient C3N-01192, head CT series (160 slices)",
    "dcm_qa_ct_ge_head_gantry_tilt": "dcm_qa_ct (github.com/neurolabusc), GE head CT with gantry tilt (28 slices)",
    "formats": "niivue-images NIfTI/NRRD/MetaImage samples (CT_pitch.nii.gz, FLAIR.nrrd, mha.mha, chris_t1.nii.gz)",
}
REQUIRE_ENV = "MRVIEWER_REQUIRE_TEST_DATA"


def data_required() -> bool:
    """True where the real data must be there (``.ci/run`` sets MRVIEWER_REQUIRE_TEST_DATA=1)."""
    return os.environ.get(REQUIRE_ENV, "").strip() not in ("", "0")


def missing_data(d: Path) -> list[str]:
    return [name for name in REAL_DATA if not (d / name).is_dir()]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real data folder ``<repo>/../shared/data`` (a copy lies beside the clone in CI).

    Without it the test skips, naming what it needs and where it comes from; with
    MRVIEWER_REQUIRE_TEST_DATA=1 (CI) it fails instead, so that CI never skips a data test.
    """
    d = REPO.parent / "shared" / "data"
    missing = missing_data(d)
    if missing:
        what = "; ".join(f"{name}/ ({REAL_DATA[name]})" for name in missing)
        msg = (f"needs the real test data in {d} (../shared/data beside the clone; sources in README, "
               f"'Test data'): missing {what}")
        if data_required():
            pytest.fail(f"{msg} [{REQUIRE_ENV}=1: data tests must not skip]", pytrace=False)
        pytest.skip(msg)
    return d


def pytest_report_header(config):
    """Name the GL the pixel tests run on (tolerances are stated for Mesa 22 and Mesa 25)."""
    lines = []
    try:
        from mrviewer.render.context import create_context, gl_info
        ctx = create_context(330)
        info = gl_info(ctx)
        ctx.release()
        lines.append(f"GL: {info['GL_RENDERER']} / {info['GL_VERSION']}")
    except Exception as exc:          # the gl_ctx fixture fails the GL tests with the full message
        lines.append(f"GL: unavailable ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})")
    missing = missing_data(REPO.parent / "shared" / "data")
    lines.append("real test data: " + ("../shared/data found" if not missing else
                 f"missing {', '.join(missing)}: its tests " + ("FAIL" if data_required() else "skip")))
    return lines


@pytest.fixture
def cache_env(tmp_path, monkeypatch):
    """A private pre-processing cache folder (MRVIEWER_CACHE) with the default size limit."""
    from mrviewer.preprocess import cache
    folder = tmp_path / "cache"
    monkeypatch.setenv("MRVIEWER_CACHE", str(folder))
    monkeypatch.delenv(cache.MAX_GB_ENV, raising=False)
    return folder


@pytest.fixture(scope="session")
def gl_ctx():
    """A headless OpenGL 3.3+ context through EGL (Mesa llvmpipe on CI). Never skips: no GL fails."""
    from mrviewer.render.context import create_context
    ctx = create_context(330)
    yield ctx
    ctx.release()
