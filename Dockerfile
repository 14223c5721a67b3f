# capillary on the official DOLFINx image of the version the project pins
# (pyproject.toml: dolfinx-solver-real==0.11.0.post0 -> DOLFINx 0.11.0).
# The image already has DOLFINx, PETSc (real), MPI, and ADIOS2 built with MPI
# and Python bindings; we add adios4dolfinx (--no-deps: it would otherwise
# ask for a `fenics-dolfinx` distribution) and capillary with its pure-Python
# dependencies (no `wheels` extra: that would pull a second DOLFINx).
#
#   docker build -t capillary .
#   docker run --rm -v "$PWD/results:/work/results" capillary capillary info
#   docker run --rm capillary mpirun -n 2 capillary info
FROM dolfinx/dolfinx:v0.11.0

ENV PIP_BREAK_SYSTEM_PACKAGES=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1

# pymeshlab (surface smoothing and remeshing of image surfaces) needs libGL
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/capillary
COPY pyproject.toml README.md ./
COPY capillary ./capillary
RUN python3 -m pip install --no-deps adios4dolfinx==0.11.0 \
 && python3 -m pip install ".[test]" \
 && python3 -c "import adios2, adios4dolfinx, dolfinx, capillary; assert adios2.is_built_with_mpi"

COPY tests ./tests
COPY examples ./examples
WORKDIR /work
CMD ["capillary", "info"]
