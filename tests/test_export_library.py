"""build_fmus.export_library: the patched pythonfmu export library goes into the FMUs, or a clear fallback."""
from __future__ import annotations

import zipfile

import pytest

from masfdi.build_fmus import builder, export_library  # noqa: E402


def test_every_fmu_carries_the_patched_library(built_network):
    try:
        patched = export_library.build().read_bytes()
    except export_library.ExportLibraryError as exc:
        pytest.fail(f"the export library cannot be built here, so the FMUs abort non-Python hosts: {exc}")
    prebuilt = (builder.PYTHONFMU_DIR / "resources/binaries/linux64/libpythonfmu-export.so").read_bytes()
    assert patched != prebuilt
    for fmu in sorted(built_network("actuator").glob("*.fmu")):
        with zipfile.ZipFile(fmu) as zf:
            assert zf.read(f"binaries/linux64/{fmu.stem}.so") == patched, fmu.name


def test_the_patch_removes_the_second_teardown():
    source = export_library.patched_sources()["pythonfmu/PySlaveInstance.cpp"].decode()
    assert "void onLibraryUnload()" not in source
    assert "std::shared_ptr<PyState> pyState{};" in source  # the one teardown left: its static destructor


def test_a_patch_that_no_longer_matches_names_the_file(monkeypatch):
    name, old, new = export_library.PATCHES[0]
    monkeypatch.setattr(export_library, "PATCHES", ((name, old.replace("destructor", "constructor"), new),))
    with pytest.raises(export_library.ExportLibraryError, match=r"PySlaveInstance\.cpp: the patch does not match"):
        export_library.patched_sources()


def test_without_a_compiler_the_build_warns_once_and_uses_pythonfmus_binary(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # nothing cached: it must compile
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.warns(RuntimeWarning, match=r"cannot be built \(.*no-such-compiler --version failed") as record:
        kit = builder._Kit()
    assert len(record) == 1
    prebuilt = (builder.PYTHONFMU_DIR / "resources/binaries/linux64/libpythonfmu-export.so").read_bytes()
    assert ("linux64", ".so", prebuilt) in kit.binaries
