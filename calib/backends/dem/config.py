"""Build-time switches of the engine.

PARALLEL: compile the per-pair and per-particle kernels with Numba's
parallel backend. Off by default: on this shared 2-core machine the thread
pool's launch latency (tens of microseconds per kernel, far more when the
cores are busy) costs more than it gains at a few thousand spheres, and
calibration runs one simulation per process anyway. Set the environment
variable CALIB_DEM_PARALLEL=1 before the first import to switch it on.
Results do not depend on it: forces are gathered per particle in a fixed
order either way.
"""

import os

PARALLEL = os.environ.get("CALIB_DEM_PARALLEL", "0") == "1"

# Numba's on-disk cache links callees into each caller's cached code, so a
# cached step loop would keep the kernels of the other setting; the parallel
# build is therefore never cached.
CACHE = not PARALLEL
