import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from slipdiff.cli import main

EXE = str(Path(sys.executable).with_name("slipdiff"))


def _run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def _said(err: str) -> list[str]:
    """The lines slipdiff wrote on stderr, without the progress bars."""
    return [line for line in err.replace("\r", "\n").splitlines() if line.startswith("slipdiff")]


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
    proc = subprocess.run([EXE, "inspect", str(tmp_path / "missing.obj")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "no such file" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("case", ["random bytes", "a cup as a gear"])
def test_a_piped_run_that_fails_on_bad_input_writes_one_line_and_nothing_else(tmp_path, shared_meshes, case):
    """As a script or CI job sees it (stderr a pipe): exit 2 and the one line, no progress bar before it
    (they are drawn on a terminal only), no warning of torch's (its forward-mode autodiff, used by the
    cylinder fits, warns on first use), and no dataset or variant (a failed `generate` writes its report)."""
    if case == "random bytes":
        bad = tmp_path / "scan.stl"
        bad.write_bytes(bytes(range(256)) * 20)
        args, said = ["generate", "--mesh", str(bad), "--category", "container"], "slipdiff: scan: "
    else:
        args, said = ["augment", str(shared_meshes / "container_cup.stl"), "--preset", "gear"], "slipdiff: error: this mesh is not a gear"
    proc = subprocess.run([EXE, *args, "--out", str(tmp_path / "run")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith(said) and "\r" not in proc.stderr, proc.stderr
    assert not (tmp_path / "run" / "dataset").exists() and not list(tmp_path.glob("run/*.ply"))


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


@pytest.mark.parametrize("args,message", [
    (["generate", "--variants", "0"], "--variants: must be at least 1"),
    (["generate", "--variants", "-1"], "--variants: must be at least 1"),
    (["augment", "mug", "--variants", "0", "--out", "x"], "--variants: must be at least 1"),
    (["generate", "--objects", "foo"], "no built-in object 'foo'"),
    (["generate", "--stage2", "mine"], "invalid choice: 'mine'"),
    (["generate", "--friction", "0"], "--friction: must be > 0"),
    (["generate", "--mesh", "cup.stl"], "--mesh needs --category"),
    (["generate", "--device", "tpu"], "unknown device 'tpu'"),
    (["augment", "mug", "--device", "tpu", "--out", "x"], "unknown device 'tpu'"),
    pytest.param(["generate", "--objects", "mug", "--device", "cuda"], "--device cuda: torch sees no CUDA GPU",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is here")),
])
def test_bad_arguments_get_one_line_and_exit_code_2(capsys, tmp_path, args, message):
    code, out, err = _run(capsys, *args, *([] if "--out" in args else ["--out", str(tmp_path / "run")]))
    assert code == 2 and message in err and err.count("\n") == 1 and "dataset:" not in out
    assert not (tmp_path / "run").exists()


def test_an_out_that_is_a_file_is_refused(capsys, tmp_path):
    (tmp_path / "file").write_text("")
    code, _, err = _run(capsys, "generate", "--objects", "hex_nut", "--out", str(tmp_path / "file"))
    assert code == 2 and "is a file, not a folder" in err and err.count("\n") == 1


@pytest.mark.parametrize("content", [bytes(range(256)) * 12, None])
def test_a_broken_mesh_file_fails_the_run_with_one_line(capsys, tmp_path, shared_meshes, content):
    path = tmp_path / "broken.stl"
    path.write_bytes(content if content is not None else (shared_meshes / "container_cup.stl").read_bytes()[:2000])
    code, out, err = _run(capsys, "generate", "--mesh", str(path), "--category", "container", "--out", str(tmp_path / "run"))
    lines = _said(err)
    assert code == 2 and len(lines) == 1 and lines[0].startswith("slipdiff: broken: ") and "Traceback" not in err
    assert "no dataset" in out


@pytest.mark.parametrize("preset,missing", [("gear", "missing teeth"), ("fastener", "missing head, shank"),
                                            ("bracket", "missing holes")])
def test_a_cup_is_no_gear_fastener_or_bracket(capsys, tmp_path, shared_meshes, preset, missing):
    code, _, err = _run(capsys, "augment", str(shared_meshes / "container_cup.stl"), "--preset", preset,
                        "--out", str(tmp_path / "v"))
    assert code == 2 and f"not a {preset}" in err and missing in err and err.count("\n") == 1
    assert not (tmp_path / "v").exists()


def test_an_edit_that_folds_the_surface_is_refused_before_any_output(capsys, tmp_path):
    code, _, err = _run(capsys, "augment", "mug", "--edit", "radial:wall:0.5", "--out", str(tmp_path / "v"))
    assert code == 2 and len(_said(err)) == 1 and "folds the surface over or makes it intersect itself" in _said(err)[0]
    assert not (tmp_path / "v").exists()


HELP_LOADS_NOTHING_HEAVY = """
import sys
from slipdiff.cli import main
assert main(["generate", "--help"]) == 0
assert main(["generate", "--backend", "nope"]) == 2
heavy = sorted({"torch", "trimesh", "mujoco", "lerobot", "ray"} & set(sys.modules))
print("heavy:", heavy)
"""


def test_help_and_a_mistyped_option_load_no_heavy_library():
    """`slipdiff --help` answers at once: the package and the parser load torch, trimesh and the rest
    only when a command runs (the choices come from `slipdiff.defaults`)."""
    proc = subprocess.run([sys.executable, "-c", HELP_LOADS_NOTHING_HEAVY], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "heavy: []"
    assert "--backend" in proc.stdout and "invalid choice: 'nope'" in proc.stderr


def test_the_package_names_load_on_first_use():
    import slipdiff
    from slipdiff.mesh import Mesh

    assert slipdiff.Mesh is Mesh and "load_builtin" in dir(slipdiff)
    assert set(slipdiff.__all__) >= {"Mesh", "prepare", "detect_regions", "load_object", "CATEGORIES", "SlipdiffError"}
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        slipdiff.nope
