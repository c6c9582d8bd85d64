"""The numba cache folder is keyed by every kernel source file."""

import os
from pathlib import Path

import numba

import blends.navigation as nav


def test_every_kernel_module_is_in_the_cache_key():
    here = Path(nav.__file__).parent
    with_kernels = {p.name for p in here.glob("*.py") if "@njit" in p.read_text()}
    assert with_kernels <= set(nav._KERNEL_FILES)


def test_cache_folder_follows_the_sources(monkeypatch, tmp_path):
    if not os.environ.get("NUMBA_CACHE_DIR"):  # a user's own cache folder wins
        assert numba.config.CACHE_DIR == str(nav._kernel_cache_dir())
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert nav._kernel_cache_dir().parent == tmp_path / "blends" / "numba"
