"""The machine a benchmark ran on: cores, platform, numpy and its BLAS, thread pools."""

from __future__ import annotations

import os
import platform

import numpy as np


def machine() -> dict:
    info = {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
            "python": platform.python_version(), "numpy": np.__version__}
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        info["numpy_blas"] = f"{blas.get('name')} {blas.get('version')}"
        info["openblas_configuration"] = blas.get("openblas configuration")
    except Exception:  # older numpy: no dict mode
        info["numpy_blas"] = "unknown"
    try:
        import threadpoolctl
        info["threadpools"] = [{k: p[k] for k in ("internal_api", "version", "num_threads")}
                               for p in threadpoolctl.threadpool_info()]
    except ImportError:
        pass
    return info
