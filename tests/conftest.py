"""Test-session setup: four XLA CPU devices, so the sharded path runs in the tests.

Must run before jax initialises its backend (conftest is imported before test modules).
Arrays not explicitly sharded live on device 0, so single-device tests are unaffected.
"""

import os

flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count=4".strip()
