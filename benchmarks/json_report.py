"""The JSON report every benchmark script writes (no jax import: safe before XLA setup)."""

from __future__ import annotations

import datetime
import json
import os
from pathlib import Path


def write(out: Path, benchmark: str, args, **fields) -> dict:
    """Write ``{benchmark, timestamp, cpu_count, args, **fields}`` to ``out`` as JSON.

    ``args`` is the script's argparse namespace (paths stored as strings). Returns the
    report and prints where it went.
    """
    report = {
        "benchmark": benchmark,
        "timestamp": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "cpu_count": os.cpu_count(),
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        **fields,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")
    return report
