# capillary: one-command set-up, tests and demo.
#   make install   create .venv with the FEniCSx stack (ADIOS2 build cached in ~/.cache/capillary)
#   make test      serial tests, then the MPI tests under the venv's `mpirun -n 2`
#   make demo      `mpirun -n 2 capillary run examples/demo.toml` (branched villus), prints the summary
#   make demo-image  the same from a segmented image stack (examples/demo-image.toml)
VENV    ?= .venv
PY      := $(VENV)/bin/python
MPIRUN  := $(VENV)/bin/mpirun
PYTEST  := $(PY) -m pytest -p no:cacheprovider

.PHONY: install test test-serial test-mpi clean demo demo-image

install:
	@bash scripts/install.sh

test: install
	$(MAKE) --no-print-directory test-serial
	$(MAKE) --no-print-directory test-mpi

test-serial:
	$(PYTEST) -m "not mpi" tests

# A rank that fails inside a collective leaves the other waiting for ever:
# the MPI half is capped (seconds) so that a deadlock fails CI instead of hanging it.
MPI_TEST_TIMEOUT ?= 1200
test-mpi:
	timeout -k 10 $(MPI_TEST_TIMEOUT) $(MPIRUN) -n 2 $(PYTEST) -m mpi tests

# demo: the whole 3D pipeline on 2 ranks (built-in branched villus), prints the summary
demo: install
	$(MPIRUN) -n 2 $(PY) -m capillary run examples/demo.toml

# demo-image: the same pipeline from a segmented image stack (examples/branched-stack.tif)
demo-image: install
	$(MPIRUN) -n 2 $(PY) -m capillary run examples/demo-image.toml

clean:
	rm -rf results .pytest_cache
