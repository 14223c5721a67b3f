"""Packaging facts that CI can check without Docker: the Dockerfile's base
image is the DOLFINx version the project pins, .ci/run calls `make test`."""

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def pinned_dolfinx_version() -> str:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    wheels = meta["project"]["optional-dependencies"]["wheels"]
    (pin,) = [w for w in wheels if w.startswith("dolfinx-solver-real==")]
    m = re.fullmatch(r"dolfinx-solver-real==(\d+\.\d+\.\d+)(\.post\d+)?", pin)
    assert m, pin
    return m.group(1)


def test_dockerfile_base_matches_pinned_dolfinx():
    text = (ROOT / "Dockerfile").read_text()
    froms = re.findall(r"^FROM\s+(\S+)", text, flags=re.M)
    assert froms, "Dockerfile has no FROM line"
    image, _, tag = froms[0].rpartition(":")
    assert image.endswith("dolfinx/dolfinx"), image
    assert tag == f"v{pinned_dolfinx_version()}", (tag, pinned_dolfinx_version())


def test_installed_dolfinx_is_the_pinned_one():
    import dolfinx

    assert dolfinx.__version__.startswith(pinned_dolfinx_version())


def test_dockerfile_does_not_pull_a_second_dolfinx():
    lines = (ROOT / "Dockerfile").read_text().splitlines()
    text = "\n".join(ln for ln in lines if not ln.lstrip().startswith("#"))
    assert "[wheels" not in text and "dolfinx-solver-real" not in text
    assert "adios4dolfinx==0.11.0" in text and "--no-deps" in text


def test_pure_dependencies_exclude_the_binary_stack():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    deps = " ".join(meta["project"]["dependencies"]).lower()
    for binary in ("dolfinx", "petsc", "mpich", "adios2", "mpi4py"):
        assert binary not in deps, binary


def test_ci_runs_make_test():
    lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert "make test" in lines
