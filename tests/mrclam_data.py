"""Where the real-data tests find MR.CLAM Dataset 6: RELLOC_MRCLAM, else ../shared/data/mrclam6
beside the checkout (conftest's mrclam_present skips or fails a module's tests where it is absent)."""

import os
from pathlib import Path

DATA = Path(os.environ.get("RELLOC_MRCLAM", Path(__file__).resolve().parents[2] / "shared" / "data" / "mrclam6"))
