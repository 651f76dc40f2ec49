"""The commands' persistent compilation cache (`experiments.study.compilation_cache`):
where it goes, per CPU kind, and how a user turns it off or moves it. (That a program
read back gives the same bits is what the whole suite relies on: its CLI subprocesses
share one cache.)"""

from __future__ import annotations

import os

import pytest

from experiments.study.compilation_cache import ENV_VAR, cache_dir

MACHINE = {"cpu": "AMD EPYC", "arch": "x86_64", "features": ["avx2", "fma"],
           "backend": "cpu"}


def test_the_default_is_a_folder_per_cpu_kind_under_home():
    here = cache_dir({}, None, MACHINE, "/home/u")
    assert here.startswith(os.path.join("/home/u", ".cache", "rlmeta", "jax") + os.sep)
    assert cache_dir({}, None, dict(MACHINE), "/home/u") == here  # deterministic
    wider = cache_dir({}, None, {**MACHINE, "features": ["avx2", "avx512f", "fma"]}, "/home/u")
    assert wider != here  # another instruction set compiles other code


def test_the_users_settings_come_first():
    assert cache_dir({}, "/tmp/jax-own", MACHINE, "/home/u") == "/tmp/jax-own"
    assert cache_dir({ENV_VAR: "/data/cache"}, "/tmp/jax-own", MACHINE, "/h") == "/data/cache"
    assert cache_dir({ENV_VAR: "off"}, "/tmp/jax-own", MACHINE, "/h") is None
    assert cache_dir({ENV_VAR: " OFF "}, None, MACHINE, "/h") is None
    with pytest.raises(ValueError, match=f"{ENV_VAR} is empty"):
        cache_dir({ENV_VAR: " "}, None, MACHINE, "/h")
