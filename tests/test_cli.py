import json
import subprocess
import sys
from pathlib import Path

import pytest

from slipdiff.cli import main


def _run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_objects_json(capsys):
    code, out, _ = _run(capsys, "objects", "--json")
    rows = json.loads(out)
    assert code == 0
    assert {r["category"] for r in rows} == {"gear", "fastener", "bracket", "container"}
    assert all(set(r) >= {"name", "category", "vertices", "regions"} for r in rows)
    mug = next(r for r in rows if r["name"] == "mug")
    assert {"wall", "inner_wall", "bottom", "handle", "rim"} <= set(mug["regions"])


def test_inspect_real_mesh_json_in_input_units(capsys, shared_meshes, tmp_path):
    png = tmp_path / "regions.png"
    code, out, _ = _run(capsys, "inspect", str(shared_meshes / "container_cup.stl"), "--json", "--png", str(png))
    data = json.loads(out)
    assert code == 0 and data["watertight"] is True
    assert set(data) >= {"vertices", "faces", "watertight", "repairs", "scale", "regions"}
    cyl = max((r for r in data["regions"] if r["kind"] == "cylinder"), key=lambda r: r["vertex_count"])
    assert set(cyl) >= {"kind", "vertex_count", "rms", "center", "axis", "radius", "height", "newton_iterations"}
    assert cyl["radius"] == pytest.approx(0.027, rel=0.01)  # metres, as in the file
    assert png.stat().st_size > 10_000


def test_inspect_builtin_table(capsys):
    code, out, _ = _run(capsys, "inspect", "hex_nut")
    assert code == 0 and "cylinder" in out and "bore" in out


@pytest.mark.parametrize("content", [b"", b"\x00\xff garbage" * 100])
def test_bad_input_is_one_line_and_nonzero(capsys, tmp_path, content):
    path = tmp_path / "bad.stl"
    path.write_bytes(content)
    code, out, err = _run(capsys, "inspect", str(path))
    assert code != 0 and out == ""
    assert err.startswith("slipdiff: error:") and err.count("\n") == 1 and "Traceback" not in err


def test_console_script_reports_missing_path_without_traceback(tmp_path):
    exe = Path(sys.executable).with_name("slipdiff")
    proc = subprocess.run([str(exe), "inspect", str(tmp_path / "missing.obj")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "no such file" in proc.stderr and "Traceback" not in proc.stderr


def test_demo_of_a_file_takes_units_or_a_size_not_both(capsys, shared_meshes):
    anchor = str(shared_meshes / "bracket_anchor.off")
    code, _, err = _run(capsys, "demo", anchor, "--units", "mm", "--size", "0.1")
    assert code == 2 and "not both" in err and err.count("\n") == 1
    code, _, err = _run(capsys, "demo", anchor, "--size", "0")
    assert code == 2 and "--size: must be > 0" in err and err.count("\n") == 1


def test_inspect_remeshes_a_cad_export_unless_told_off(capsys, shared_meshes):
    path = str(shared_meshes / "bracket_joint.off")
    code, out, _ = _run(capsys, "inspect", path, "--json")
    assert code == 0 and any("remeshed" in r for r in json.loads(out)["repairs"])
    code, out, _ = _run(capsys, "inspect", path, "--json", "--remesh", "off")
    assert code == 0 and json.loads(out)["repairs"] == [] and json.loads(out)["vertices"] == 221
    code, _, err = _run(capsys, "inspect", path, "--remesh", "fine")
    assert code == 2 and "not an edge length" in err and err.count("\n") == 1
