"""Packaging: every package is listed in pyproject.toml, and the configuration ships inside the
package, so that ``conf/`` is found from an installed wheel as well as from the checkout."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_pyproject_lists_every_package_of_the_source_tree():
    tomllib = pytest.importorskip("tomllib")  # Python ≥ 3.11
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "rknn_torch").rglob("__init__.py")
    } | {"rknn_torch.conf"}
    assert listed == found, (
        f"pyproject.toml packages: missing {sorted(found - listed)}, extra {sorted(listed - found)}"
    )


def test_the_wheel_carries_the_configuration_and_composes_outside_the_checkout(tmp_path):
    """Build the wheel, unpack it somewhere else and compose a paper experiment from it alone."""
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    (wheel,) = tmp_path.glob("rknn_torch-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in (
        "rknn_torch/conf/config.yaml",
        "rknn_torch/conf/pretrain.yaml",
        "rknn_torch/conf/plant/cstr.yaml",
    ):
        assert f in names, f"{f} is not in the wheel"
    assert "rknn_torch/conf/experiment/vdv_uncertain.yaml" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = (
        "import rknn_torch.app.compose as c; "
        "cfg = c.compose_config(['experiment=vdv_uncertain']); "
        "print(c.conf_dir(), cfg['plant']['name'], cfg['case']['estimate'])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=tmp_path,  # not the checkout: nothing can be found relative to it
        env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"},
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    where, plant, est = out.stdout.split(maxsplit=2)
    assert where.startswith(str(site)), f"the configuration came from {where}, not the installed package"
    assert plant == "van_de_vusse" and "C_A0" in est
