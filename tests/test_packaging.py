"""The package as a user installs it: a wheel and an sdist build, and the wheel works in a fresh venv."""

import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_and_sdist_build_and_the_wheel_runs_in_a_fresh_venv(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "build", "--no-isolation", "--outdir", str(dist), str(ROOT)],
        check=True,
        capture_output=True,
    )
    wheel, sdist = next(dist.glob("*.whl")), next(dist.glob("*.tar.gz"))
    names = zipfile.ZipFile(wheel).namelist()
    shipped = {
        "rpca_torch/py.typed",
        "rpca_torch/data/text.py",
        "rpca_torch/normals.py",
        "rpca_torch/weights/rpcanet.pt",
    }
    assert shipped | {"rpca_torch/weights/rpcanet.json"} <= set(names)
    assert any(n.endswith("licenses/LICENSE") for n in names)
    assert any(n.endswith("/LICENSE") for n in tarfile.open(sdist).getnames())

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    subprocess.run(
        pip + [f"torch=={torch.__version__.split('+')[0]}"], check=True, capture_output=True
    )  # torch first, as the README says
    subprocess.run(pip + [str(wheel)], check=True, capture_output=True)
    python = str(venv / "bin" / "python")
    assert (
        "usage: rpca-denoise"
        in subprocess.run(
            [str(venv / "bin" / "rpca-denoise"), "--help"], check=True, capture_output=True, text=True
        ).stdout
    )
    demo = subprocess.run(
        [python, "-m", "rpca_torch.demo", "--output-dir", str(tmp_path / "demo"), "--points", "2000"],
        check=True,
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert "no picture: matplotlib is not installed" in demo.stdout and (tmp_path / "demo" / "denoised.ply").exists()
    imported = subprocess.run(
        [
            python,
            "-c",
            "import rpca_torch, torch; rpca_torch.RPCANet.pretrained()(torch.rand(300, 3)); print(rpca_torch.__file__)",
        ],
        check=True,
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert str(venv) in imported.stdout
