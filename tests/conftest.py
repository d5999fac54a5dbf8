"""The slow tests first: spread over several workers (pytest-xdist), the minutes-long ones then
start at once and the short ones fill in beside them, rather than one long test ending the run alone."""

import os

import pytest
from mrclam_data import DATA


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: files' order kept within


@pytest.fixture(scope="module")
def mrclam_present():
    """The real-data tests' MR.CLAM Dataset 6 (mrclam_data.DATA): skipped where it is absent, failed under CI."""
    if not (DATA / "Barcodes.dat").exists():
        message = f"MR.CLAM Dataset 6 not found at {DATA} (set RELLOC_MRCLAM to its folder)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
