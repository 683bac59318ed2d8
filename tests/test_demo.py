import re

from plyfile import PlyData

from rpca_torch.demo import main


def test_demo_writes_ply_and_png_and_reduces_the_error(tmp_path, capsys):
    assert main(["--output-dir", str(tmp_path), "--points", "4000"]) == 0
    out = capsys.readouterr().out
    noisy = float(re.search(r"noisy input\s+([\d.]+)", out).group(1))
    ours = float(re.search(r"rpca_torch \(paper defaults\)\s+([\d.]+)", out).group(1))
    assert ours < 0.7 * noisy
    auto = float(re.search(r"rpca_torch preset\('auto'\)\s+([\d.]+)", out).group(1))
    assert auto < 0.7 * noisy
    denoised = PlyData.read(str(tmp_path / "denoised.ply"))["vertex"]
    assert denoised.count == 4000 and {"x", "nx"} <= set(denoised.data.dtype.names)
    assert (tmp_path / "noisy.ply").stat().st_size > 0
    assert (tmp_path / "before_after.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_without_matplotlib_writes_the_clouds_and_says_why_no_picture(tmp_path, capsys, monkeypatch):
    """A plain install (no viz extra): the PLY files, a one-line note, exit 0."""
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *args: None if name == "matplotlib" else find_spec(name, *args)
    )
    assert main(["--output-dir", str(tmp_path), "--points", "2000"]) == 0
    assert "matplotlib is not installed" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["denoised.ply", "noisy.ply"]
