"""numba's cache is cleared when any kernel source changes, not only the cached function's own file."""

from rtc.runtime import kernelcache


def _tree(root):
    (root / "rtc" / "__pycache__").mkdir(parents=True)
    (root / "streams").mkdir()
    (root / "processes").mkdir()
    (root / "rtc" / "loop.py").write_text("import numba\nfrom streams import layout as L\n"
                                         "@numba.njit\ndef f(): return g() + L.WORD\n")
    (root / "streams" / "layout.py").write_text("WORD = 3\n")
    (root / "rtc" / "prims.py").write_text("import numba\n@numba.njit\ndef g(): return 1\n")
    (root / "rtc" / "plain.py").write_text("x = 1\n")
    return root / "rtc" / "__pycache__" / "loop.f-4.py311.nbi", root / "rtc" / "__pycache__" / "loop.f-4.py311.1.nbc"


def _cache(files):
    for f in files:
        f.write_bytes(b"cached")


def test_a_change_in_a_callee_file_clears_the_callers_cache(tmp_path):
    files = _tree(tmp_path)
    stamp = tmp_path / "stamp"
    kernelcache.ensure_fresh(tmp_path, stamp)  # first call: records the sources
    _cache(files)
    assert kernelcache.ensure_fresh(tmp_path, stamp) == 0  # nothing changed: the cache stays
    assert all(f.exists() for f in files)
    (tmp_path / "rtc" / "prims.py").write_text("import numba\n@numba.njit\ndef g(): return 2\n")
    assert kernelcache.ensure_fresh(tmp_path, stamp) == 2
    assert not any(f.exists() for f in files)


def _edit_then_refresh(tmp_path, relpath: str, text: str):
    """A recorded tree with cached objects; edit one file; (files removed, cache files)."""
    files = _tree(tmp_path)
    stamp = tmp_path / "stamp"
    kernelcache.ensure_fresh(tmp_path, stamp)
    _cache(files)
    (tmp_path / relpath).write_text(text)
    return kernelcache.ensure_fresh(tmp_path, stamp), files


def test_a_change_in_a_module_a_kernel_takes_constants_from_clears_the_cache(tmp_path):
    removed, files = _edit_then_refresh(tmp_path, "streams/layout.py", "WORD = 4\n")  # no numba in it
    assert removed == 2 and not any(f.exists() for f in files)


def test_a_file_no_kernel_imports_does_not_clear_the_cache(tmp_path):
    removed, files = _edit_then_refresh(tmp_path, "rtc/plain.py", "x = 2\n")
    assert removed == 0 and all(f.exists() for f in files)


def test_the_project_kernels_are_all_found():
    names = {p.name for p in kernelcache.kernel_sources()}
    assert {"prims.py", "core.py", "ctrl.py", "kernel.py", "integrator.py", "wfs.py", "layout.py", "status.py"} <= names
