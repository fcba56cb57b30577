"""The command line: design JSON, build, ssp; one-line errors with exit code 2."""
import json
import subprocess
import sys
import zipfile
import pytest


def masfdi(*args, cwd):
    return subprocess.run([sys.executable, "-m", "masfdi", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def test_design_json_has_the_documented_keys(tmp_path):
    proc = masfdi("design", "--scenario", "sensor", "--json", "--save", str(tmp_path / "d.json"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["scenario"] == "sensor" and [a["agent"] for a in out["agents"]] == [1, 2, 3, 4]
    keys = {"agent", "neighbors", "stable", "spectral_abscissa", "h2_norm", "hminus_index", "hminus_band",
            "objective", "signature_margin", "gain", "baseline", "isolation"}
    for a in out["agents"]:
        assert keys <= set(a)
        assert set(a["baseline"]) >= keys - {"agent", "neighbors", "gain", "baseline"}
        iso = a["isolation"]
        assert iso["auto"]["chosen"] in ("structured", "dc-ratio", "L0") and iso["auto"]["reason"]
        if iso["structural_zero"]:
            assert iso["max_off_signature_dc"] < 1e-9
    # the per-agent choice docs/method.md documents for the paper's sensor scenario
    assert [a["isolation"]["auto"]["chosen"] for a in out["agents"]] == ["structured", "dc-ratio", "structured", "dc-ratio"]
    a1 = out["agents"][0]
    assert a1["neighbors"] == [2, 3, 4] and len(a1["gain"]) == 11 and len(a1["gain"][0]) == 6
    assert a1["hminus_band"] == [0.0, 1.0]
    assert (tmp_path / "d.json").is_file()


@pytest.mark.slow
def test_build_from_a_saved_design_and_export_ssp(tmp_path):
    assert masfdi("design", "--save", "d.json", cwd=tmp_path).returncode == 0
    proc = masfdi("build", "--design", "d.json", "--out", "fmus", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.name for p in (tmp_path / "fmus").glob("*.fmu"))
    assert names == sorted(f"agent{i}_{r}.fmu" for i in (1, 2, 3, 4) for r in ("stimulus", "plant", "observer"))
    report = tmp_path / "report.json"
    report.write_text(json.dumps([{"scenario": "actuator", "thresholds": {"1": 0.5, "2": 0.25, "3": 0.125, "4": 2.0}}]))
    proc = masfdi("ssp", "--design", "d.json", "--thresholds-from", "report.json", "--out", "net.ssp", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    ssd = zipfile.ZipFile(tmp_path / "net.ssp").read("SystemStructure.ssd").decode()
    assert 'name="J_th"' in ssd and "0.125" in ssd


@pytest.mark.slow
def test_bad_inputs_are_one_line_and_exit_2(tmp_path):
    (tmp_path / "broken.json").write_text("{")
    for args, words in [(("build", "--design", "nope.json", "--out", "x"), "nope.json: (file): no such file"),
                        (("build", "--design", "broken.json", "--out", "x"), "broken.json: (file)"),
                        (("design", "missing.toml"), "missing.toml: (file): no such file"),
                        (("ssp", "--thresholds-from", "broken.json", "--out", "x.ssp"), "broken.json: (file)")]:
        proc = masfdi(*args, cwd=tmp_path)
        assert proc.returncode == 2, (args, proc.stderr)
        assert words in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.ssp").exists()


@pytest.mark.slow
def test_debug_shows_the_traceback_and_version_prints(tmp_path):
    proc = masfdi("--debug", "design", "missing.toml", cwd=tmp_path)
    assert proc.returncode != 0 and "Traceback" in proc.stderr and "SpecError" in proc.stderr
    proc = masfdi("design", "missing.toml", cwd=tmp_path)
    assert "Traceback" not in proc.stderr
    from masfdi import __version__
    proc = masfdi("--version", cwd=tmp_path)
    assert proc.returncode == 0 and proc.stdout.strip() == f"masfdi {__version__}"
