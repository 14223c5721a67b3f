#!/usr/bin/env bash
# One-command set-up of the capillary stack (called by `make install`).
#
# Creates .venv with Python >= 3.12, installs the DOLFINx 0.11 wheel stack
# (dolfinx-solver-real with PETSc/SLEPc/MPICH), the pure-Python dependencies,
# adios4dolfinx (--no-deps: it requires a `fenics-dolfinx` distribution, which
# the wheel does not declare, and without --no-deps pip silently falls back to
# adios4dolfinx 0.7.0) and ADIOS2 built from its PyPI sdist with MPI and Python
# bindings (PyPI's adios2 wheel is serial, and adios4dolfinx refuses it).  The ADIOS2 build tree is
# cached outside the checkout, keyed by ADIOS2, Python and MPICH versions, so
# that a second clone installs it with `cmake --install` in seconds.
#
# Idempotent: a stamp file records the hash of the inputs; a re-run with the
# same inputs only re-verifies.  Finishes by verifying the stack under
# `mpirun -n 2`.
set -euo pipefail

here=$(cd "$(dirname "$0")/.." && pwd)
cd "$here"

VENV=${VENV:-$here/.venv}
ADIOS2_VERSION=2.12.1.1001
DOLFINX_WHEEL="dolfinx-solver-real==0.11.0.post0"
A4D="adios4dolfinx==0.11.0"
PATCHELF_VERSION=0.17.2.4
CACHE_ROOT=${CAPILLARY_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/capillary}

log() { printf '[install] %s\n' "$*" >&2; }
die() { printf '[install] ERROR: %s\n' "$*" >&2; exit 1; }

# ---------------------------------------------------------------- python ---
find_python() {
    local c
    local candidates=()
    [ -n "${PYTHON:-}" ] && candidates+=("$PYTHON")
    for c in python3.12 python3.13; do
        command -v "$c" >/dev/null 2>&1 && candidates+=("$(command -v "$c")")
    done
    for c in "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12*/bin/python3.12 \
             "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.13*/bin/python3.13 \
             /usr/local/bin/python3.12 /usr/bin/python3.12 \
             /usr/local/bin/python3.13 /usr/bin/python3.13 \
             "$(command -v python3 2>/dev/null || true)"; do
        [ -x "$c" ] && candidates+=("$c")
    done
    for c in "${candidates[@]}"; do
        if "$c" -c 'import sys, venv; sys.exit(0 if sys.version_info >= (3, 12) else 1)' \
                >/dev/null 2>&1; then
            echo "$c"; return 0
        fi
    done
    return 1
}

if [ ! -x "$VENV/bin/python" ]; then
    py=$(find_python) || die "no Python >= 3.12 found (tried \$PYTHON, python3.12, python3.13, pyenv's versions). The DOLFINx wheel needs Python >= 3.12: install one (e.g. 'pyenv install 3.12') or set PYTHON=/path/to/python3.12."
    log "creating $VENV with $py ($("$py" --version))"
    "$py" -m venv "$VENV"
fi
PY="$VENV/bin/python"
PIP=("$PY" -m pip --disable-pip-version-check --no-input)
pyver=$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')

# Inputs that decide what is installed: the stamp is their hash.
stamp="$VENV/.capillary-install-stamp"
inputs_hash=$( { cat pyproject.toml scripts/install.sh scripts/constraints.txt; echo "$pyver"; } | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$inputs_hash" ] && [ "${FORCE:-0}" != 1 ]; then
    log "stack already installed for these inputs; verifying only"
else
    # ------------------------------------------------------- wheels ---
    log "installing the DOLFINx wheel stack and pure-Python dependencies"
    "${PIP[@]}" install -q --upgrade pip wheel
    "${PIP[@]}" install -q -c scripts/constraints.txt -e ".[wheels,test]"
    "${PIP[@]}" install -q -c scripts/constraints.txt --no-deps "$A4D"

    # ------------------------------------------------------- ADIOS2 ---
    mpich_ver=$("$PY" -c 'from importlib.metadata import version; print(version("mpich"))')
    key="adios2-${ADIOS2_VERSION}-py${pyver}-mpich${mpich_ver}-r2"
    cdir="$CACHE_ROOT/$key"
    if [ ! -f "$cdir/BUILD_OK" ]; then
        log "building ADIOS2 $ADIOS2_VERSION with MPI into $cdir (about 10 minutes on 2 cores; cached afterwards)"
        rm -rf "$cdir"; mkdir -p "$cdir"
        "${PIP[@]}" download -q --no-deps --no-binary adios2 -d "$cdir/src" "adios2==$ADIOS2_VERSION"
        tar -xzf "$cdir"/src/adios2-*.tar.gz -C "$cdir/src"
        srcdir=$(find "$cdir/src" -maxdepth 1 -mindepth 1 -type d -name 'adios2-*' | head -1)
        gen=(); command -v ninja >/dev/null 2>&1 && gen=(-G Ninja)
        cmake -S "$srcdir" -B "$cdir/build" "${gen[@]}" -DCMAKE_BUILD_TYPE=Release \
            -DCMAKE_INSTALL_PREFIX="$cdir/prefix" -DPython_EXECUTABLE="$PY" \
            -DCMAKE_PREFIX_PATH="$VENV" -DMPI_C_COMPILER="$VENV/bin/mpicc" -DMPI_CXX_COMPILER="$VENV/bin/mpicxx" \
            -DCMAKE_INSTALL_RPATH='$ORIGIN;$ORIGIN/../../..;$ORIGIN/..' -DCMAKE_INSTALL_RPATH_USE_LINK_PATH=OFF \
            -DADIOS2_USE_MPI=ON -DADIOS2_USE_Python=ON -DADIOS2_USE_PIP=OFF \
            -DADIOS2_USE_Fortran=OFF -DADIOS2_USE_HDF5=OFF -DADIOS2_USE_SST=OFF \
            -DADIOS2_USE_DataMan=OFF -DADIOS2_USE_ZeroMQ=OFF -DADIOS2_USE_CURL=OFF \
            -DADIOS2_USE_ZFP=OFF -DADIOS2_USE_SZ=OFF -DADIOS2_USE_MGARD=OFF \
            -DADIOS2_USE_BZip2=OFF -DADIOS2_USE_PNG=OFF -DADIOS2_USE_Blosc2=OFF \
            -DADIOS2_USE_Campaign=OFF -DADIOS2_USE_AWSSDK=OFF -DADIOS2_USE_Kokkos=OFF \
            -DADIOS2_USE_CUDA=OFF -DADIOS2_USE_XRootD=OFF \
            -DBUILD_TESTING=OFF -DADIOS2_BUILD_EXAMPLES=OFF > "$cdir/configure.log" 2>&1 \
            || { tail -40 "$cdir/configure.log" >&2; die "ADIOS2 configure failed (log: $cdir/configure.log)"; }
        grep -qE "^ +Python +: +ON" "$cdir/configure.log" || { grep -A30 "Features" "$cdir/configure.log" >&2 || true; die "ADIOS2 configured without Python bindings (is mpi4py importable in $VENV?)"; }
        cmake --build "$cdir/build" -j"$(nproc)" > "$cdir/build.log" 2>&1 \
            || { tail -40 "$cdir/build.log" >&2; die "ADIOS2 build failed (log: $cdir/build.log)"; }
        rm -rf "$cdir/src"/adios2-*.tar.gz
        touch "$cdir/BUILD_OK"
    else
        log "using cached ADIOS2 build $cdir"
    fi
    cmake --install "$cdir/build" --prefix "$VENV" > "$VENV/adios2-install.log" 2>&1 \
        || { tail -20 "$VENV/adios2-install.log" >&2; die "ADIOS2 install failed"; }
    cp "$cdir/build/install_manifest.txt" "$VENV/adios2-install-manifest.txt"
    # The venv's mpicc links with -rpath <first venv>/lib; the cached build is
    # shared by every clone, so drop absolute RUNPATH entries and keep the
    # $ORIGIN-relative ones (every library ADIOS2 needs lives in this venv).
    "${PIP[@]}" install -q "patchelf==$PATCHELF_VERSION"
    while IFS= read -r lib; do
        case "$lib" in *.so|*.so.*) ;; *) continue ;; esac
        [ -L "$lib" ] || [ ! -f "$lib" ] && continue
        rp=$("$VENV/bin/patchelf" --print-rpath "$lib" 2>/dev/null) || continue
        keep=$(printf '%s' "$rp" | tr ':' '\n' | grep -v '^/' | awk '!seen[$0]++' | paste -sd: -)
        [ "$rp" = "$keep" ] || "$VENV/bin/patchelf" --set-rpath "$keep" "$lib"
    done < "$VENV/adios2-install-manifest.txt"
    echo "$inputs_hash" > "$stamp"
fi

# ------------------------------------------------------------ pymeshlab ---
# pymeshlab (MeshLab's filters: surface smoothing and remeshing of image
# surfaces) loads the system's libGL.so.1 (Debian/Ubuntu package libgl1).
if ! "$PY" -c "import pymeshlab" >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        log "pymeshlab needs libGL.so.1: installing the system package libgl1"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libgl1 >/dev/null
    fi
    "$PY" -c "import pymeshlab" || die "pymeshlab cannot be imported (it needs libGL.so.1: install the system package libgl1, e.g. 'apt-get install libgl1')"
fi

# --------------------------------------------------------------- verify ---
log "verifying the stack under mpirun -n 2"
verify=$(mktemp --suffix=.py "${TMPDIR:-/tmp}/capillary-verify.XXXXXX")
trap 'rm -f "$verify"' EXIT
cat > "$verify" <<'EOF'
from mpi4py import MPI
import dolfinx, petsc4py, adios2, adios4dolfinx, gmsh, pymeshlab  # noqa: F401
from petsc4py import PETSc
comm = MPI.COMM_WORLD
assert comm.size == 2, f"expected 2 ranks, got {comm.size}"
assert adios2.is_built_with_mpi, "adios2 is not built with MPI"
mesh = dolfinx.mesh.create_unit_cube(comm, 2, 2, 2)
n = comm.allreduce(mesh.topology.index_map(3).size_local)
assert n == 48, n
if comm.rank == 0:
    print(f"[install] ok: DOLFINx {dolfinx.__version__}, PETSc {'.'.join(map(str, PETSc.Sys.getVersion()))}, "
          f"ADIOS2 {adios2.__version__} (MPI), adios4dolfinx {adios4dolfinx.__version__}, 2 ranks")
EOF
"$VENV/bin/mpirun" -n 2 "$PY" "$verify" || die "verification failed (see above); re-run with FORCE=1 make install"
