"""The package: manifest found by npe2 (wheel and editable), a Qt-free core."""

import subprocess
import sys
import zipfile
from importlib import resources
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]


def test_core_imports_without_qt_or_napari():
    code = ("import sys, napari_grain3d, napari_grain3d.cli; "
            "bad = [m for m in sys.modules if m.split('.')[0] in "
            "('napari', 'qtpy', 'PyQt5', 'PyQt6', 'PySide2', 'PySide6', 'magicgui', 'vispy')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_manifest_is_inside_the_installed_package():
    installed = resources.files("napari_grain3d") / "napari.yaml"
    assert installed.is_file()
    assert installed.read_text() == (ROOT / "napari.yaml").read_text()


def test_npe2_validates_the_manifest_with_imports():
    npe2 = Path(sys.executable).with_name("npe2")
    r = subprocess.run([str(npe2), "validate", "napari-grain3d", "--imports"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "valid" in (r.stdout + r.stderr).lower()


def test_wheel_contains_the_manifest(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    wheel = next(tmp_path.glob("napari_grain3d-*.whl"))
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        assert "napari_grain3d/napari.yaml" in names
        # the bundled sample's relaxed structures travel with the wheel
        shipped = {p.name for p in (ROOT / "src/napari_grain3d/data").glob("*.npz")}
        assert shipped and all(f"napari_grain3d/data/{n}" in names for n in shipped)
        assert z.read("napari_grain3d/napari.yaml").decode() == (ROOT / "napari.yaml").read_text()
        ep = next(n for n in names if n.endswith("entry_points.txt"))
        assert "napari_grain3d:napari.yaml" in z.read(ep).decode()


def test_sample_data_contribution_opens_with_its_pixel_size():
    from napari_grain3d._sample_data import grain_boundary_sample

    (data, meta, kind), = grain_boundary_sample()
    assert kind == "image" and data.shape == (512, 512)
    assert meta["scale"] == (80 / 512, 80 / 512)
